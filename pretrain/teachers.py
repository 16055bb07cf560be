"""``coworld-rl pretrain teachers``: train the frozen Stage 2 teachers once.

The semantic teacher (V-JEPA 2) learns with the JEPA objective on our frames (masked latent
prediction against its EMA target encoder); the geometric teacher learns to predict the rasterised
drivable area, lane boundaries, agent occupancy and distances from the image. Both see the current
frame and the 8 future frames of every training scene. The full preset loads pretrained V-JEPA 2
weights (``--teachers.jepa.jepa-model``) and trains only the geometric teacher.

Run folder: ``OUT/teachers/{config.json, metrics.jsonl, checkpoint/}``; ``checkpoint/`` is what
:meth:`coworld_rl.models.teachers.Teachers.from_checkpoint` reads. A killed run resumes exactly
(the JEPA mask generator's state is saved with the others).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import torch

from coworld_rl.config import cli, seed_everything
from coworld_rl.data import SUBSETS, iterate_batches, load_scenes
from coworld_rl.models.teachers import GeoConfig, JEPAConfig, Teachers, TeachersConfig, geometry_targets
from coworld_rl.trainer import OptimConfig, Trainer, finished_run


@dataclass
class TeachersRunConfig:
    """``pretrain teachers`` options."""

    data: Path = Path("data/tiny")
    """Data directory written by ``coworld-rl collect``."""
    out: Path = Path("runs/tiny")
    """Run folder; the teachers go to ``OUT/teachers``."""
    subset: str = "auto"
    """Training scenes: ``auto`` (challenging when the manifest lists it, else all, warned), ``challenging`` or
    ``all``."""
    limit: int = 0
    """Use at most this many training scenes (0 = all)."""
    threads: int = 1
    """torch CPU threads."""
    device: str = "cpu"
    """Torch device."""
    teachers: TeachersConfig = field(default_factory=TeachersConfig)
    """The two teachers."""
    optim: OptimConfig = field(
        default_factory=lambda: OptimConfig(
            steps=240, batch_size=8, lr=1e-3, warmup_steps=20, log_every=10, ckpt_every=100
        )
    )
    """Optimisation."""

    def __post_init__(self) -> None:
        if self.subset not in SUBSETS:
            raise ValueError(f"TeachersRunConfig.subset must be one of {SUBSETS}, got {self.subset!r}")
        if self.limit < 0:
            raise ValueError(f"TeachersRunConfig.limit must be >= 0, got {self.limit}")


def tiny() -> TeachersRunConfig:
    return TeachersRunConfig()


def full() -> TeachersRunConfig:
    return TeachersRunConfig(
        data=Path("data/full"),
        out=Path("runs/full"),
        device="cuda",
        threads=8,
        teachers=TeachersConfig(
            jepa=JEPAConfig(image_size=256, patch_size=16, jepa_model="facebook/vjepa2-vitl-fpc64-256"),
            geo=GeoConfig(image_size=256, width=64, feature_dim=256, raster_size=64),
        ),
        optim=OptimConfig(steps=20000, batch_size=32, lr=3e-4, warmup_steps=500, ckpt_every=1000),
    )


def load_train_scenes(data: Path, subset: str, split: str = "train", limit: int = 0):
    """Scenes of ``split`` from ``data`` (``subset`` as :func:`~coworld_rl.data.load_scenes`); exits
    with a clear message when there are none."""
    scenes = load_scenes(data, split, subset=subset, limit=limit or None)
    if not scenes:
        raise SystemExit(f"{data}: no {subset!r} scenes in split {split!r}")
    return scenes


def precompute_rasters(scenes, geo_cfg, chunk: int = 8) -> dict[str, torch.Tensor]:
    """Geometry rasters ``(1+T, 5, R, R)`` of every scene, once (they never change)."""
    out = {}
    for batch in iterate_batches(scenes, chunk):
        _, r = geometry_targets(batch, geo_cfg)
        out.update({s.scene_id: r[i] for i, s in enumerate(batch.scenes)})
    return out


def train_teachers(cfg: TeachersRunConfig) -> Path:
    """Train both teachers; returns the checkpoint folder."""
    torch.set_num_threads(cfg.threads)
    seed_everything(cfg.optim.seed)
    scenes = load_train_scenes(cfg.data, cfg.subset, limit=cfg.limit)
    model = Teachers(cfg.teachers).to(cfg.device)
    if cfg.teachers.jepa.jepa_model:  # pretrained V-JEPA 2 stays frozen; only the geometry teacher learns
        model.jepa.requires_grad_(False)
        cfg.teachers.w_jepa = 0.0
    run_dir = Path(cfg.out) / "teachers"
    if finished_run(run_dir, Teachers.STAGE, cfg, cfg.optim.steps):
        print(f"teachers: {run_dir} is finished with this config ({cfg.optim.steps} steps); nothing to do")
        return run_dir / "checkpoint"
    gen = torch.Generator().manual_seed(cfg.optim.seed)  # JEPA masks; its state is in every checkpoint
    trainer = Trainer(model, cfg.optim, run_dir, stage=Teachers.STAGE, config=cfg, generators={"mask": gen})
    rasters = precompute_rasters(scenes, cfg.teachers.geo)

    def loss_fn(batch):
        r = torch.stack([rasters[s.scene_id] for s in batch.scenes]).to(cfg.device)
        out = model.loss(batch.to(cfg.device), generator=gen, rasters=r)
        if cfg.teachers.w_jepa == 0.0:
            out = {k: v for k, v in out.items() if k != "loss_jepa"}
        return out

    def batches(epoch):
        return iterate_batches(scenes, cfg.optim.batch_size, shuffle=True, seed=cfg.optim.seed + epoch, drop_last=True)

    if len(scenes) < cfg.optim.batch_size:
        raise SystemExit(f"{cfg.data}: {len(scenes)} training scenes < batch_size {cfg.optim.batch_size}")
    metrics = trainer.fit(loss_fn, batches, desc="teachers")
    print(
        f"teachers: {trainer.step} steps, "
        + ", ".join(f"{k}={v:.4g}" for k, v in metrics.items() if k.startswith(("loss", "jepa", "geo")))
    )
    print(f"checkpoint: {trainer.ckpt_dir}")
    return trainer.ckpt_dir


PRESETS = {"tiny": tiny, "full": full}
run = train_teachers
"""The job's ``run(cfg)``: :func:`train_teachers`."""


def main(argv: list[str] | None = None) -> int:
    run(cli(PRESETS, argv, prog="coworld-rl pretrain teachers", description=__doc__))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
