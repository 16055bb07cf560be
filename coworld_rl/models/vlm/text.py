"""Text and image inputs of the expert-token VLM: the driving prompt c_t, the offline BPE tokenizer,
the Qwen2-VL patch layout, and the token sequence with expert placeholders.

Sequence of one sample (right-padded in a batch)::

    <|vision_start|> <|image_pad|> x n_img <|vision_end|>  prompt tokens  <|expert|> x K   <|pad|>...

The K expert placeholders are the enabled groups in the order sem, geo, dyn, traj (causal attention:
the trajectory tokens see every other token). Their input embeddings are replaced by learnable
parameters in :class:`coworld_rl.models.vlm.model.ExpertVLM`.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
import torch.nn.functional as F
from torch import Tensor

from coworld_rl.types import Command

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
"""Qwen2-VL's image normalisation (OpenAI CLIP statistics)."""

TINY_SPECIALS = ("<|pad|>", "<|vision_start|>", "<|vision_end|>", "<|image_pad|>", "<|video_pad|>", "<|expert|>")
"""Special tokens of the offline tokenizer (Qwen's names, plus the expert placeholder)."""


# ============================================================================================ prompt
def driving_prompt(command: int, history: Tensor, velocity: Tensor, acceleration: Tensor) -> str:
    """The driving task prompt c_t of one scene: command, ego history, velocity, acceleration.

    ``history (H, 3)`` ego-frame poses, ``velocity (2,)``, ``acceleration (2,)``. Numbers are
    rounded (speed to 0.5 m/s) so that the offline BPE learns one token per frequent value.
    """
    phrase = Command(int(command)).phrase
    vx, vy = (float(v) for v in velocity)
    ax, ay = (float(a) for a in acceleration)
    speed = round(2 * (vx * vx + vy * vy) ** 0.5) / 2
    hist = " ".join(f"({float(x):.0f},{float(y):.1f})" for x, y, _ in history[:-1].tolist())
    return (
        f"Command: {phrase}. Speed: {speed:.1f} m/s. Velocity: {vx:.1f} {vy:.1f}. "
        f"Acceleration: {ax:.1f} {ay:.1f}. History: {hist}. Plan:"
    )


def batch_prompts(batch) -> list[str]:
    """Prompts of a SceneBatch, built from its tensors (``command``, ``history``, ``velocity``, ``acceleration``)."""
    return [
        driving_prompt(
            int(batch.command[i]), batch.history[i].cpu(), batch.velocity[i].cpu(), batch.acceleration[i].cpu()
        )
        for i in range(len(batch.command))
    ]


def tokenizer_corpus(prompts: Sequence[str]) -> list[str]:
    """Training text for the BPE: the given prompts plus a sweep of every rounded value the prompt
    can show, so that unseen speeds/positions still tokenise into learned pieces."""
    sweep = [f"Speed: {s / 2:.1f} m/s. Velocity: {s / 2:.1f} {(s % 7) / 10 - 0.3:.1f}." for s in range(0, 100)]
    sweep += [f"History: ({x:.0f},{(x % 9) / 2 - 2:.1f})" for x in range(-80, 20)]
    sweep += [
        f"Command: {Command(c).phrase}. Acceleration: {a / 10:.1f} {-a / 10:.1f}. Plan:"
        for c in range(4)
        for a in range(-60, 61, 3)
    ]
    return list(prompts) + sweep


# ============================================================================================ tokenizer
class TextTokenizer:
    """A thin adapter over a ``tokenizers.Tokenizer`` (tiny, offline BPE) or a transformers
    tokenizer (full preset): ``encode(text) -> ids`` and ``id(token) -> int``."""

    def __init__(self, tok, kind: str):
        self.tok, self.kind = tok, kind

    @classmethod
    def train_bpe(cls, corpus: Sequence[str], vocab_size: int) -> TextTokenizer:
        """Train a byte-level BPE on ``corpus`` (offline, milliseconds)."""
        from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers

        tok = Tokenizer(models.BPE())
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size,
            special_tokens=list(TINY_SPECIALS),
            initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
            show_progress=False,
        )
        tok.train_from_iterator(list(corpus), trainer=trainer)
        return cls(tok, "bpe")

    @classmethod
    def from_json(cls, text: str) -> TextTokenizer:
        from tokenizers import Tokenizer

        return cls(Tokenizer.from_str(text), "bpe")

    @classmethod
    def from_pretrained(cls, model_id: str) -> TextTokenizer:
        from transformers import AutoTokenizer

        try:
            return cls(AutoTokenizer.from_pretrained(model_id), "hf")
        except OSError as e:
            raise FileNotFoundError(
                f"VLMConfig.model_id={model_id!r}: cannot load its tokenizer "
                f"(local folder or a cached hub id needed): {e}"
            ) from e

    def to_json(self) -> str:
        if self.kind != "bpe":
            raise ValueError(
                "only the offline BPE tokenizer is stored in the checkpoint; the full preset reloads model_id"
            )
        return self.tok.to_str()

    @property
    def vocab_size(self) -> int:
        return self.tok.get_vocab_size() if self.kind == "bpe" else len(self.tok)

    def encode(self, text: str) -> list[int]:
        if self.kind == "bpe":
            return self.tok.encode(text).ids
        return self.tok(text, add_special_tokens=False)["input_ids"]

    def id(self, token: str) -> int:
        i = self.tok.token_to_id(token) if self.kind == "bpe" else self.tok.convert_tokens_to_ids(token)
        if i is None or (self.kind == "hf" and i == self.tok.unk_token_id):
            raise KeyError(f"tokenizer has no token {token!r}")
        return int(i)


# ============================================================================================ image
def patchify_images(images_u8: Tensor, size: int, patch: int, merge: int, temporal: int = 2) -> tuple[Tensor, Tensor]:
    """uint8 ``(B, 3, h, w)`` -> Qwen2-VL ``pixel_values (B·gh·gw, 3·temporal·patch²)`` and
    ``image_grid_thw (B, 3)``.

    Same layout as transformers' ``Qwen2VLImageProcessorPil.patchify`` (resize to ``size``², CLIP
    normalisation, merge-window-major patch order, the still frame repeated ``temporal`` times),
    written in torch so that no PIL round trip or torchvision is needed.
    """
    if size % (patch * merge):
        raise ValueError(f"image size {size} must be a multiple of patch*merge = {patch * merge}")
    b = images_u8.shape[0]
    x = images_u8.float() / 255.0
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    x = (x - torch.tensor(CLIP_MEAN, device=x.device).view(1, 3, 1, 1)) / torch.tensor(CLIP_STD, device=x.device).view(
        1, 3, 1, 1
    )
    g = size // patch
    p = x.reshape(b, 3, g // merge, merge, patch, g // merge, merge, patch)
    p = p.permute(0, 2, 5, 3, 6, 1, 4, 7)  # (B, gh/m, gw/m, m, m, C, ph, pw)
    p = p[:, :, :, :, :, :, None].expand(*p.shape[:6], temporal, patch, patch)
    pixel_values = p.reshape(b * g * g, 3 * temporal * patch * patch)
    grid = torch.tensor([[1, g, g]] * b, dtype=torch.long, device=x.device)
    return pixel_values, grid


# ============================================================================================ sequence
def build_sequences(text_ids: Sequence[list[int]], n_img: int, n_expert: int, ids: dict[str, int]) -> dict[str, Tensor]:
    """Right-padded token sequences (see the module doc).

    ``ids`` maps ``pad``, ``vision_start``, ``vision_end``, ``image``, ``expert`` to token ids.
    Returns ``input_ids (B, L)``, ``attention_mask (B, L)``, ``mm_token_type_ids (B, L)`` (1 on image
    pads), ``lengths (B,)`` real lengths; the expert placeholders are the last ``n_expert`` real tokens.
    """
    rows = [
        [ids["vision_start"], *[ids["image"]] * n_img, ids["vision_end"], *t, *[ids["expert"]] * n_expert]
        for t in text_ids
    ]
    lengths = torch.tensor([len(r) for r in rows])
    width = int(lengths.max())
    input_ids = torch.full((len(rows), width), ids["pad"], dtype=torch.long)
    for i, r in enumerate(rows):
        input_ids[i, : len(r)] = torch.tensor(r)
    attention_mask = torch.arange(width)[None] < lengths[:, None]
    return {
        "input_ids": input_ids,
        "attention_mask": attention_mask.long(),
        "mm_token_type_ids": (input_ids == ids["image"]).int() * attention_mask.int(),
        "lengths": lengths,
    }
