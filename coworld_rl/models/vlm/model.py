"""Stage 2's expert-token VLM (paper §3.3, appendix A.2) and its "VLM only" planner.

Qwen3-VL (transformers) reads the current ego-centred top-down image ``batch.image`` and the driving
prompt c_t (:func:`coworld_rl.models.vlm.text.driving_prompt`). Four groups of learnable expert
tokens are appended after the text; the hidden states at their positions are H_sem, H_geo, H_dyn,
H_traj; the image and text positions are H_ctx. An MLP head on H_traj[-1] regresses the (T, 3)
trajectory in a normalised space; it is the planner of the "VLM only" rows (no future input).

* tiny preset: the model is built from a small config, with an offline byte-level BPE tokenizer
  trained on our prompts and saved in the checkpoint (``tokenizer.json``); it never touches the hub.
* full preset: ``model_id`` (``Qwen/Qwen3-VL-2B-Instruct``, a local folder or a cached hub id) gives
  weights and tokenizer; a missing model is a :class:`FileNotFoundError` naming the id.

Disabled groups have no parameters; :meth:`ExpertVLM.expert_tokens` returns them as zero-size
``(B, 0, d_vlm)`` tensors. The trajectory group is always on (it is the "EgoT" of every Table 4 row).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from coworld_rl.checkpoint import CheckpointError, find_checkpoint, load_checkpoint
from coworld_rl.models.vlm.text import TextTokenizer, batch_prompts, build_sequences, patchify_images, tokenizer_corpus
from coworld_rl.types import POSE_DIM, T_PLAN

GROUPS = ("sem", "geo", "dyn", "traj")
"""Expert-token groups, in sequence order."""


# =========================================================================================== config
@dataclass
class VLMConfig:
    """The VLM backbone and its expert tokens."""

    model_id: str = ""
    """Full preset: local folder or hub id of Qwen3-VL (``Qwen/Qwen3-VL-2B-Instruct``). Empty = tiny config."""
    hidden_size: int = 96
    """Text hidden size d_vlm (tiny only)."""
    num_layers: int = 2
    """Text decoder layers (tiny only)."""
    num_heads: int = 4
    """Text attention heads (tiny only); head_dim = hidden_size / num_heads."""
    num_kv_heads: int = 2
    """Text key/value heads (tiny only)."""
    vision_depth: int = 2
    """Vision tower blocks (tiny only)."""
    vision_hidden: int = 64
    """Vision tower width (tiny only)."""
    patch_size: int = 8
    """Vision patch size (the full model uses 16)."""
    merge_size: int = 2
    """Spatial merge of the vision tower (2x2 patches -> one image token)."""
    image_size: int = 64
    """The front image is resized to this square (multiple of patch_size·merge_size)."""
    vocab_size: int = 512
    """Offline BPE vocabulary (tiny only)."""
    n_sem: int = 16
    """Semantic expert tokens (= pooled JEPA target tokens; 2 per future frame)."""
    n_geo: int = 16
    """Geometric expert tokens (= pooled geometry target tokens; 2 per future frame)."""
    n_dyn: int = 8
    """Dynamic expert tokens (the world model's condition sequence)."""
    n_traj: int = 8
    """Trajectory expert tokens; the head reads the last one."""
    use_sem: bool = True
    """Enable the semantic group."""
    use_geo: bool = True
    """Enable the geometric group."""
    use_dyn: bool = True
    """Enable the dynamic group."""
    head_hidden: int = 256
    """Hidden width of the trajectory MLP head and of the projections."""
    expert_token: str = "<|expert|>"
    """Placeholder token of the expert positions (its embedding is overwritten). Full preset: any
    single token of the Qwen vocabulary, e.g. ``<|box_start|>``."""
    pad_token: str = "<|pad|>"
    """Padding token (full preset: ``<|endoftext|>``)."""

    def __post_init__(self) -> None:
        if self.image_size % (self.patch_size * self.merge_size):
            raise ValueError(
                f"VLMConfig.image_size {self.image_size} must be a multiple of patch_size*merge_size "
                f"= {self.patch_size * self.merge_size}"
            )
        if self.hidden_size % self.num_heads or (self.hidden_size // self.num_heads) % 2:
            raise ValueError(
                f"VLMConfig.hidden_size {self.hidden_size} / num_heads {self.num_heads} must be an even head_dim"
            )
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"VLMConfig.num_heads {self.num_heads} must be a multiple of num_kv_heads {self.num_kv_heads}"
            )
        for g in GROUPS:
            if getattr(self, f"n_{g}") < 1:
                raise ValueError(
                    f"VLMConfig.n_{g} must be >= 1, got {getattr(self, f'n_{g}')} (switch a group off with use_{g})"
                )

    def enabled(self, group: str) -> bool:
        return group == "traj" or bool(getattr(self, f"use_{group}"))

    def n_tokens(self, group: str) -> int:
        """Tokens of ``group`` in the sequence (0 when the group is off)."""
        return getattr(self, f"n_{group}") if self.enabled(group) else 0

    @property
    def label(self) -> str:
        """Table 4 row name, e.g. ``EgoT+Sem+Dyn``."""
        return "+".join(["EgoT"] + [n for g, n in (("geo", "Geo"), ("sem", "Sem"), ("dyn", "Dyn")) if self.enabled(g)])


def _tiny_qwen_config(cfg: VLMConfig, ids: dict[str, int], vocab: int):
    from transformers import Qwen3VLConfig

    head_dim = cfg.hidden_size // cfg.num_heads
    half = head_dim // 2  # mrope_section sums to head_dim / 2 (t, h, w)
    sec = [half - 2 * (half // 3), half // 3, half // 3]
    qc = Qwen3VLConfig(
        text_config=dict(
            vocab_size=vocab,
            hidden_size=cfg.hidden_size,
            intermediate_size=2 * cfg.hidden_size,
            num_hidden_layers=cfg.num_layers,
            num_attention_heads=cfg.num_heads,
            num_key_value_heads=cfg.num_kv_heads,
            head_dim=head_dim,
            max_position_embeddings=2048,
            rope_parameters={
                "rope_type": "default",
                "rope_theta": 10000.0,
                "mrope_section": sec,
                "mrope_interleaved": True,
            },
        ),
        vision_config=dict(
            depth=cfg.vision_depth,
            hidden_size=cfg.vision_hidden,
            intermediate_size=2 * cfg.vision_hidden,
            num_heads=4,
            patch_size=cfg.patch_size,
            spatial_merge_size=cfg.merge_size,
            temporal_patch_size=2,
            out_hidden_size=cfg.hidden_size,
            deepstack_visual_indexes=list(range(cfg.vision_depth)),
            in_channels=3,
            num_position_embeddings=max(16, (cfg.image_size // cfg.patch_size) ** 2),
        ),
        image_token_id=ids["image"],
        video_token_id=ids["video"],
        vision_start_token_id=ids["vision_start"],
        vision_end_token_id=ids["vision_end"],
    )
    return qc


# =========================================================================================== interface
@dataclass
class ExpertTokens:
    """Expert hidden states of a batch (float tensors; detached when the VLM is frozen).

    ``sem (B, n_sem, d_vlm)``, ``geo (B, n_geo, d_vlm)``, ``dyn (B, n_dyn, d_vlm)``,
    ``traj (B, n_traj, d_vlm)``: hidden states at the expert positions, in sequence order; a disabled
    group is a zero-size ``(B, 0, d_vlm)`` tensor. ``ctx (B, L_ctx, d_vlm)``: the non-expert (image +
    text) states, right-padded; ``ctx_mask (B, L_ctx)`` bool, True = real token.
    """

    sem: Tensor
    geo: Tensor
    dyn: Tensor
    traj: Tensor
    ctx: Tensor
    ctx_mask: Tensor

    def group(self, name: str) -> Tensor:
        return getattr(self, name)


class ExpertVLM(nn.Module):
    """Qwen3-VL + four groups of learnable expert tokens + projections + trajectory head.

    Parameters: ``qwen`` (``Qwen3VLModel``), ``tokens_<group>`` (n, d_vlm) for enabled groups,
    ``traj_head`` (d_vlm -> T·3, normalised), ``sem_proj`` / ``geo_proj`` / ``dyn_proj`` (to the
    teacher / world-model spaces, created by :meth:`add_projections`), buffers ``traj_mean`` /
    ``traj_std`` (T, 3).
    """

    STAGE = "stage2"

    def __init__(
        self, cfg: VLMConfig, tokenizer: TextTokenizer, qwen_config: Any | None = None, load_pretrained: bool = True
    ):
        super().__init__()
        self.cfg = cfg
        self.tokenizer = tokenizer
        names = {
            "pad": cfg.pad_token,
            "vision_start": "<|vision_start|>",
            "vision_end": "<|vision_end|>",
            "image": "<|image_pad|>",
            "video": "<|video_pad|>",
            "expert": cfg.expert_token,
        }
        try:
            self.ids = {k: tokenizer.id(v) for k, v in names.items()}
        except KeyError as e:
            raise ValueError(f"VLMConfig: {e}; the tokenizer must hold {sorted(names.values())}") from e
        self.qwen = self._build_backbone(qwen_config, load_pretrained)
        qc = self.qwen.config
        self.qwen_config_json = qc.to_json_string()
        self.patch = int(qc.vision_config.patch_size)
        self.merge = int(qc.vision_config.spatial_merge_size)
        self.temporal = int(qc.vision_config.temporal_patch_size)
        if cfg.image_size % (self.patch * self.merge):
            raise ValueError(
                f"VLMConfig.image_size {cfg.image_size} is not a multiple of the model's patch*merge "
                f"= {self.patch * self.merge}"
            )
        self.n_img = (cfg.image_size // self.patch // self.merge) ** 2
        d = self.d_vlm = int(qc.text_config.hidden_size)
        for g in GROUPS:
            if cfg.enabled(g):
                self.register_parameter(f"tokens_{g}", nn.Parameter(torch.randn(getattr(cfg, f"n_{g}"), d) * 0.02))
        self.traj_head = nn.Sequential(
            nn.LayerNorm(d), nn.Linear(d, cfg.head_hidden), nn.GELU(), nn.Linear(cfg.head_hidden, T_PLAN * POSE_DIM)
        )
        self.register_buffer("traj_mean", torch.zeros(T_PLAN, POSE_DIM))
        self.register_buffer("traj_std", torch.ones(T_PLAN, POSE_DIM))
        self.sem_proj: nn.Module | None = None
        self.geo_proj: nn.Module | None = None
        self.dyn_proj: nn.Module | None = None

    # ------------------------------------------------------------------------------ building
    def _build_backbone(self, qwen_config, load_pretrained: bool) -> nn.Module:
        from transformers import Qwen3VLConfig, Qwen3VLModel

        cfg = self.cfg
        if qwen_config is not None:  # from a checkpoint: the stored config, weights loaded after
            qc = qwen_config if isinstance(qwen_config, Qwen3VLConfig) else Qwen3VLConfig.from_dict(qwen_config)
            return Qwen3VLModel(qc)
        if cfg.model_id:
            from transformers import Qwen3VLForConditionalGeneration

            try:
                if load_pretrained:
                    return Qwen3VLForConditionalGeneration.from_pretrained(cfg.model_id).model
                return Qwen3VLModel(Qwen3VLConfig.from_pretrained(cfg.model_id))
            except OSError as e:
                raise FileNotFoundError(
                    f"VLMConfig.model_id={cfg.model_id!r}: cannot load Qwen3-VL (give a local "
                    f"folder or a hub id cached locally): {e}"
                ) from e
        if self.tokenizer.vocab_size > cfg.vocab_size:
            raise ValueError(
                f"tokenizer has {self.tokenizer.vocab_size} tokens > VLMConfig.vocab_size {cfg.vocab_size}"
            )
        qc = _tiny_qwen_config(cfg, self.ids, cfg.vocab_size)
        qc._attn_implementation = "sdpa"
        return Qwen3VLModel(qc)

    def add_projections(self, d_jepa: int | None, d_geo: int | None, cond_dim: int | None) -> None:
        """Create the lightweight adaptors H_sem -> JEPA space, H_geo -> geometry space, H_dyn -> the
        world model's condition space (each only when its group is on and its size is known)."""
        d, h = self.d_vlm, self.cfg.head_hidden

        def mlp(out: int) -> nn.Module:
            return nn.Sequential(nn.LayerNorm(d), nn.Linear(d, h), nn.GELU(), nn.Linear(h, out))

        if self.cfg.use_sem and d_jepa:
            self.sem_proj = mlp(d_jepa)
        if self.cfg.use_geo and d_geo:
            self.geo_proj = mlp(d_geo)
        if self.cfg.use_dyn and cond_dim:
            self.dyn_proj = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, cond_dim))

    def set_traj_stats(self, futures: Tensor) -> None:
        """Normalise trajectory targets per (t, dim) with the training set's mean / std. ``futures (M, T, 3)``."""
        self.traj_mean.copy_(futures.mean(0))
        self.traj_std.copy_(futures.std(0).clamp_min(torch.tensor([0.5, 0.5, 0.02]).to(futures)))

    # ------------------------------------------------------------------------------ forward
    @property
    def expert_layout(self) -> list[tuple[str, int]]:
        return [(g, self.cfg.n_tokens(g)) for g in GROUPS]

    @property
    def n_expert(self) -> int:
        return sum(n for _, n in self.expert_layout)

    def _expert_matrix(self) -> Tensor:
        return torch.cat([getattr(self, f"tokens_{g}") for g, n in self.expert_layout if n], 0)  # (K, d)

    def encode_inputs(self, batch) -> dict[str, Tensor]:
        """Token ids, masks and pixel values of a SceneBatch (see :func:`build_sequences`)."""
        text = [self.tokenizer.encode(p) for p in batch_prompts(batch)]
        seq = build_sequences(text, self.n_img, self.n_expert, self.ids)
        pv, grid = patchify_images(batch.image, self.cfg.image_size, self.patch, self.merge, self.temporal)
        seq.update(pixel_values=pv, image_grid_thw=grid)
        return seq

    def hidden_states(self, batch) -> tuple[Tensor, Tensor]:
        """Last hidden states ``(B, L, d)`` of the VLM on a SceneBatch and the real lengths ``(B,)``."""
        dev = self.traj_mean.device
        seq = {k: v.to(dev) for k, v in self.encode_inputs(batch).items()}
        ids, attn = seq["input_ids"], seq["attention_mask"]
        emb = self.qwen.get_input_embeddings()(ids)
        mask = ids == self.ids["expert"]
        b = ids.shape[0]
        emb = emb.masked_scatter(mask[..., None], self._expert_matrix().to(emb.dtype)[None].expand(b, -1, -1))
        # M-RoPE ids must be passed: with inputs_embeds alone transformers falls back to 1-D positions
        pos, _ = self.qwen.get_rope_index(
            ids, mm_token_type_ids=seq["mm_token_type_ids"], image_grid_thw=seq["image_grid_thw"], attention_mask=attn
        )
        pv = seq["pixel_values"].to(emb.dtype)
        out = self.qwen(
            inputs_embeds=emb,
            attention_mask=attn,
            position_ids=pos,
            pixel_values=pv,
            image_grid_thw=seq["image_grid_thw"],
            use_cache=False,
        )
        return out.last_hidden_state, seq["lengths"]

    def expert_tokens(self, batch) -> ExpertTokens:
        """The Stage 3 interface: expert and context hidden states of a SceneBatch (see :class:`ExpertTokens`)."""
        h, lengths = self.hidden_states(batch)
        b, _, d = h.shape
        k = self.n_expert
        start = (lengths - k).to(h.device)
        idx = start[:, None] + torch.arange(k, device=h.device)[None]
        experts = h.gather(1, idx[..., None].expand(-1, -1, d))  # (B, K, d)
        out, o = {}, 0
        for g, n in self.expert_layout:
            out[g] = experts[:, o : o + n]
            o += n
        l_ctx = int(start.max())
        ar = torch.arange(l_ctx, device=h.device)
        ctx_mask = ar[None] < start[:, None]
        ctx = h[:, :l_ctx] * ctx_mask[..., None]
        return ExpertTokens(**out, ctx=ctx, ctx_mask=ctx_mask)

    def traj_normalised(self, tokens: ExpertTokens) -> Tensor:
        """Head output on H_traj[-1], normalised space: ``(B, T, 3)``."""
        return self.traj_head(tokens.traj[:, -1]).view(-1, T_PLAN, POSE_DIM)

    def denormalise(self, traj_n: Tensor) -> Tensor:
        return traj_n * self.traj_std + self.traj_mean

    def normalise(self, traj: Tensor) -> Tensor:
        return (traj - self.traj_mean) / self.traj_std

    @torch.no_grad()
    def plan(self, batch) -> Tensor:
        """The "VLM only" planner: ``(B, T, 3)`` ego-frame poses from the image and prompt (no future input)."""
        was = self.training
        self.eval()
        traj = self.denormalise(self.traj_normalised(self.expert_tokens(batch)))
        self.train(was)
        return traj

    # ------------------------------------------------------------------------------ checkpoints
    def extra_files(self) -> dict[str, bytes]:
        """Files stored beside the weights: the Qwen config, the tokenizer (tiny), the token ids."""
        files = {
            "qwen_config.json": self.qwen_config_json.encode(),
            "vlm_extra.json": json.dumps(
                {"vlm": asdict(self.cfg), "ids": self.ids, "proj": self.projection_sizes()}, indent=2
            ).encode(),
        }
        if self.tokenizer.kind == "bpe":
            files["tokenizer.json"] = self.tokenizer.to_json().encode()
        return files

    def projection_sizes(self) -> dict[str, int | None]:
        def out(m):
            return None if m is None else int(m[-1].out_features)

        return {"d_jepa": out(self.sem_proj), "d_geo": out(self.geo_proj), "cond_dim": out(self.dyn_proj)}

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", prefix: str = "vlm.") -> ExpertVLM:
        """Load the frozen VLM of a Stage 2 run or checkpoint folder (eval mode, no grad)."""
        ckpt_dir = find_checkpoint(path)
        ckpt = load_checkpoint(ckpt_dir, stage=cls.STAGE)
        for name in ("qwen_config.json", "vlm_extra.json"):
            if not (ckpt_dir / name).is_file():
                raise CheckpointError(f"{ckpt_dir}: Stage 2 checkpoint lacks {name}")
        extra = json.loads((ckpt_dir / "vlm_extra.json").read_text())
        try:
            cfg = VLMConfig(**extra["vlm"])
        except TypeError as e:
            raise CheckpointError(f"{ckpt_dir / 'vlm_extra.json'}: field 'vlm' does not match VLMConfig: {e}") from e
        tok_file = ckpt_dir / "tokenizer.json"
        tok = (
            TextTokenizer.from_json(tok_file.read_text())
            if tok_file.is_file()
            else TextTokenizer.from_pretrained(cfg.model_id)
        )
        model = cls(cfg, tok, qwen_config=json.loads((ckpt_dir / "qwen_config.json").read_text()))
        model.add_projections(**extra.get("proj", {}))
        state = {k[len(prefix) :]: v for k, v in ckpt.state_dict.items() if k.startswith(prefix)}
        missing, unexpected = model.load_state_dict(state, strict=False)
        if missing or unexpected:
            raise CheckpointError(
                f"{ckpt_dir}: VLM weights do not fit (missing {missing[:4]}, unexpected {unexpected[:4]})"
            )
        return model.to(device).eval().requires_grad_(False)


def build_vlm(cfg: VLMConfig, prompts: list[str] | None = None) -> ExpertVLM:
    """A fresh ExpertVLM: tiny -> train the offline BPE on ``prompts`` (plus a value sweep); full ->
    load ``cfg.model_id`` (weights and tokenizer)."""
    if cfg.model_id:
        tok = TextTokenizer.from_pretrained(cfg.model_id)
    else:
        tok = TextTokenizer.train_bpe(tokenizer_corpus(prompts or []), cfg.vocab_size)
    return ExpertVLM(cfg, tok)


class VLMPlanner:
    """``plan(batch) -> (B, T, 3)``: the trajectory head of a frozen Stage 2 VLM. ``batch`` is a
    collated batch of :class:`~coworld_rl.types.Observation` s (it reads the current image and the
    t0 ego state and command only)."""

    def __init__(self, vlm: ExpertVLM):
        self.vlm = vlm

    def plan(self, batch) -> Tensor:
        return self.vlm.plan(batch.to(self.vlm.traj_mean.device) if hasattr(batch, "to") else batch)


def load_planner(path: str | Path, device: str = "cpu") -> VLMPlanner:
    """Registry entry for stage "stage2" (``coworld-rl eval --planner <stage2 checkpoint>``)."""
    return VLMPlanner(ExpertVLM.from_checkpoint(path, device))
