"""``coworld-rl generate``: world-model strips and GIFs for test scenes.

For each chosen test scene (round-robin over the navigation commands, so left / straight / right
all show), writes ``OUT/NNN_<scene_id>.png`` with rows

* "GT" - history | ground-truth future,
* "VAE recon" - the ground-truth future through the frozen VAE (the best a latent model can do),
* "pred" - the future sampled with the scene's true prompt,
* "swapped" - sampled with another scene's command and trajectory (same noise),

and ``OUT/NNN_<scene_id>.gif`` playing GT | pred | swapped over the 12 frames.
``OUT/prompts.json`` lists the prompts used.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import torch

from coworld_rl.checkpoint import find_checkpoint
from coworld_rl.config import cli
from coworld_rl.data import atomic_write_json
from coworld_rl.models.wm import (
    TextEncoder,
    WorldModel,
    clip_frames,
    load_split,
    scene_prompt,
    strip_image,
    swap_partners,
    write_gif,
)
from coworld_rl.types import Command


@dataclass
class GenerateConfig:
    """``coworld-rl generate``."""

    ckpt: str = "runs/tiny/stage1"
    """Stage-1 run or checkpoint folder."""
    data: str = "data/tiny"
    """Data directory; the test split is used."""
    out: str = ""
    """Output folder (``""`` = ``CKPT/../plots/generate`` next to the run)."""
    n_scenes: int = 6
    """Scenes to draw."""
    steps: int = 20
    """Euler sampling steps."""
    seed: int = 0
    """Sampling noise seed."""
    scale: int = 3
    """Pixel upscaling of the frames in the images."""
    subset: str = "auto"
    """Test scenes: ``auto`` (challenging when listed, else all), ``all`` or ``challenging``."""
    text_encoder: str = "minilm"
    """Frozen text encoder (as in Stage 1)."""
    text_cache: str = ""
    """Prompt-state cache folder (``""`` = default)."""
    device: str = "cpu"
    """Torch device."""

    def __post_init__(self) -> None:
        if self.n_scenes < 1 or self.steps < 1 or self.scale < 1:
            raise ValueError(f"GenerateConfig: n_scenes, steps, scale must be >= 1, got {self}")


PRESETS = {
    "tiny": GenerateConfig,
    "full": lambda: GenerateConfig(ckpt="runs/full/stage1", data="data/full", device="cuda"),
}


def pick_scenes(scenes, n: int) -> list[int]:
    """Indices round-robin over commands (left, straight, right, unknown), in file order within each."""
    by_cmd = {c: [i for i, s in enumerate(scenes) if s.command == c] for c in Command}
    out: list[int] = []
    while len(out) < min(n, len(scenes)):
        for c in Command:
            if by_cmd[c] and len(out) < n:
                out.append(by_cmd[c].pop(0))
    return out


def _save(img_or_fn, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}{path.suffix}")
    img_or_fn(tmp)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    run(cli(PRESETS, argv, prog="coworld-rl generate", description=__doc__.splitlines()[0]))
    return 0


def run(cfg: GenerateConfig) -> Path:
    """Draw the strips and GIFs; returns the output folder."""
    wm = WorldModel.from_checkpoint(cfg.ckpt, device=cfg.device)
    run_dir = find_checkpoint(cfg.ckpt).parent  # runs/NAME/stage1
    out = Path(cfg.out) if cfg.out else run_dir / "plots" / "generate"
    out.mkdir(parents=True, exist_ok=True)
    test = load_split(cfg.data, "test", cfg.subset)
    partners = swap_partners(test)
    idx = pick_scenes(test, cfg.n_scenes)
    text = TextEncoder(cfg.text_encoder, cfg.text_cache or None, device=cfg.device)
    scenes = [test[i] for i in idx]
    others = [test[partners[i]] for i in idx]
    p_true = [scene_prompt(s) for s in scenes]
    p_swap = [scene_prompt(s, o) for s, o in zip(scenes, others)]
    frames = torch.from_numpy(clip_frames(scenes)).to(cfg.device)
    nh = wm.cfg.n_hist
    z_hist = wm.encode_frames(frames[:, :nh])
    recon = wm.decode_latents(wm.encode_frames(frames[:, nh:])).cpu().numpy()  # the frozen VAE's ceiling
    preds = []
    for prompts in (p_true, p_swap):
        cond, mask = text.encode(prompts)
        g = torch.Generator(cfg.device).manual_seed(cfg.seed)
        z = wm.sample(z_hist, cond.to(cfg.device), mask.to(cfg.device), steps=cfg.steps, generator=g)
        preds.append(wm.decode_latents(z).cpu().numpy())
    frames = frames.cpu().numpy()
    listing = []
    for k, s in enumerate(scenes):
        stem = f"{k:03d}_{s.scene_id}"
        cmd, cmd_sw = Command(s.command).phrase, Command(others[k].command).phrase
        title = f"{s.scene_id}  command: {cmd}  | swapped: {cmd_sw}"
        img = strip_image(
            [
                ("GT", frames[k, :nh], frames[k, nh:]),
                ("VAE recon", None, recon[k]),
                (f"pred ({cmd})", None, preds[0][k]),
                (f"swapped ({cmd_sw})", None, preds[1][k]),
            ],
            title=title,
            scale=cfg.scale,
        )
        _save(lambda p: img.save(p, format="PNG"), out / f"{stem}.png")
        hist = list(frames[k, :nh])
        _save(
            lambda p: write_gif(
                p,
                [
                    ("GT", hist + list(frames[k, nh:])),
                    ("pred", hist + list(preds[0][k])),
                    ("swap", hist + list(preds[1][k])),
                ],
                scale=cfg.scale,
            ),
            out / f"{stem}.gif",
        )
        listing.append(
            {"file": f"{stem}.png", "scene_id": s.scene_id, "prompt": p_true[k], "swapped_prompt": p_swap[k]}
        )
    atomic_write_json(out / "prompts.json", listing)
    print(f"generate: {len(scenes)} strips + GIFs in {out}")
    return out


if __name__ == "__main__":
    raise SystemExit(main())
