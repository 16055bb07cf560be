"""``coworld-rl pretrain stage3``: train the HMEF diffusion planner on the frozen Stage 2 model.

::

    coworld-rl pretrain stage3 --preset tiny --data DIR --stage2 runs/NAME/stage2 \
        --teachers runs/NAME/teachers --out runs/NAME

Steps: load the scenes; compute the frozen Stage 2 expert tokens and current-frame teacher tokens
once per scene and cache them in ``runs/NAME/stage3/features/{train,val}.safetensors`` (keyed by
scene ids and the source checkpoints, so a stale cache is recomputed); fit the action normaliser
on the training split's futures; train :class:`~coworld_rl.models.hmef.HMEF` with the shared
:class:`~coworld_rl.trainer.Trainer` (progress bar, ``metrics.jsonl``, checkpoints, resume);
write ``alpha.json`` (learned fusion weights) and ``summary.json``.

The checkpoint (``runs/NAME/stage3/checkpoint``) holds only the HMEF head (normaliser buffers
included); its config names the Stage 2 and teachers checkpoints that
:func:`coworld_rl.models.hmef.load_planner` loads beside it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from coworld_rl.checkpoint import clean_stale_tmp, find_checkpoint, to_jsonable
from coworld_rl.config import cli
from coworld_rl.data import atomic_write_json, load_scenes, read_tensor_cache, write_tensor_cache
from coworld_rl.models import hmef as H
from coworld_rl.models.teachers import Teachers
from coworld_rl.models.vlm import ExpertVLM
from coworld_rl.trainer import OptimConfig, Trainer

STAGE = "stage3"


@dataclass
class Stage3Config:
    """Stage 3 (HMEF) training job."""

    data: Path = Path("data/tiny")
    """Scene data directory (manifest.json + shards)."""
    stage2: Path = Path("runs/tiny/stage2")
    """Stage 2 run or checkpoint folder (the frozen expert-token VLM)."""
    teachers: Path = Path("runs/tiny/teachers")
    """Teachers run or checkpoint folder (frozen JEPA and geometry teachers)."""
    out: Path = Path("runs/tiny")
    """Run root; this stage writes to ``out/stage3``."""
    model: H.HMEFConfig = field(default_factory=H.HMEFConfig)
    """HMEF architecture and diffusion settings."""
    optim: OptimConfig = field(default_factory=OptimConfig)
    """Optimiser, schedule, logging and checkpoint cadence."""
    subset: str = "auto"
    """Training scenes: ``all``, ``challenging``, or ``auto`` (challenging when the manifest has it)."""
    limit_train: int = 0
    """Use at most this many training scenes (0 = all)."""
    limit_val: int = 0
    """Use at most this many val scenes for the in-training evaluation (0 = all; test is never read here)."""
    feature_batch: int = 32
    """Scenes per forward pass of the frozen VLM / teachers when caching features."""
    cache_features: bool = True
    """Keep the frozen features on disk under ``out/stage3/features`` and reuse them."""
    eval_every: int = 0
    """Steps between val-split ADE evaluations (0: only at the end)."""
    copycat_weight: float = 0.0
    """Weight the diffusion loss towards scenes a copycat gets wrong (0: off, the plain mean). Scene
    ``i`` gets ``w_i = 1 + copycat_weight * min(d_i / mean(d), copycat_cap)``, normalised to mean 1
    over the training scenes, with ``d_i`` the mean distance between the expert's plan and the
    constant-velocity extrapolation of the ego's t0 velocity (:func:`copycat_weights`)."""
    copycat_cap: float = 3.0
    """Cap of ``d_i / mean(d)`` in the copycat weights (a few outliers must not own the loss)."""
    device: str = "cpu"
    """Torch device."""
    threads: int = 2
    """torch.set_num_threads for this job."""

    def __post_init__(self) -> None:
        self.data, self.stage2, self.teachers, self.out = (
            Path(p) for p in (self.data, self.stage2, self.teachers, self.out)
        )
        if self.subset not in ("auto", "all", "challenging"):
            raise ValueError(f"Stage3Config.subset must be auto/all/challenging, got {self.subset!r}")
        for name in ("limit_train", "limit_val", "eval_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"Stage3Config.{name} must be >= 0, got {getattr(self, name)}")
        if self.feature_batch < 1 or self.threads < 1:
            raise ValueError("Stage3Config.feature_batch and threads must be >= 1")
        if self.copycat_weight < 0 or self.copycat_cap <= 0:
            raise ValueError(
                f"Stage3Config: copycat_weight >= 0 and copycat_cap > 0 required, got "
                f"{self.copycat_weight}, {self.copycat_cap}"
            )

    @property
    def run_dir(self) -> Path:
        return self.out / STAGE


def tiny() -> Stage3Config:
    """A few minutes on 2 CPU cores."""
    return Stage3Config(
        model=H.tiny(),
        optim=OptimConfig(steps=800, batch_size=32, lr=1e-3, warmup_steps=40, log_every=20, ckpt_every=200),
    )


def full() -> Stage3Config:
    """Paper-like settings (the paper: 60k steps, batch 256, lr 2e-5 on 16 GPUs)."""
    return Stage3Config(
        model=H.full(),
        optim=OptimConfig(steps=60000, batch_size=256, lr=2e-5, warmup_steps=1000, log_every=50, ckpt_every=2000),
        out=Path("runs/full"),
        data=Path("data/full"),
        stage2=Path("runs/full/stage2"),
        teachers=Path("runs/full/teachers"),
        feature_batch=64,
        device="cuda",
        threads=8,
    )


# ============================================================================================ data
def feature_cache_key(scenes, stage2: Path, teachers: Path) -> dict[str, str]:
    """What a feature cache depends on: the scene ids and the Stage 2 / teachers checkpoints."""

    def meta(p: Path) -> str:
        ckpt = find_checkpoint(p)
        step = json.loads((ckpt / "meta.json").read_text()).get("step")
        return f"{ckpt.resolve()}@{step}:{(ckpt / 'model.safetensors').stat().st_mtime_ns}"

    return {"scene_ids": json.dumps([s.scene_id for s in scenes]), "stage2": meta(stage2), "teachers": meta(teachers)}


def cached_features(path: Path, scenes, vlm, teachers, cfg: Stage3Config, desc: str) -> H.HMEFFeatures:
    """Load the feature cache at ``path`` if it matches (scenes and source checkpoints), else compute and write it."""
    key = feature_cache_key(scenes, cfg.stage2, cfg.teachers)
    hit = read_tensor_cache(path, key) if cfg.cache_features else None
    if hit is not None:
        return H.HMEFFeatures.from_tensors(hit[0])
    feats = H.compute_features_for(scenes, vlm, teachers, cfg.feature_batch, cfg.device, desc)
    if cfg.cache_features:
        write_tensor_cache(path, feats.tensors(), key)
    return feats


def stored_features(stage3: Path | str, scenes, stage2: Path, teachers: Path) -> H.HMEFFeatures | None:
    """The train features a Stage 3 run cached, when they are of exactly these scenes under these
    Stage 2 / teachers checkpoints (the RL job starts from them); else None."""
    hit = read_tensor_cache(
        find_checkpoint(stage3).parent / "features" / "train.safetensors", feature_cache_key(scenes, stage2, teachers)
    )
    return H.HMEFFeatures.from_tensors(hit[0]) if hit is not None else None


def feature_batches(
    feats: H.HMEFFeatures,
    future: torch.Tensor,
    batch_size: int,
    seed: int,
    epoch: int,
    device: str,
    weight: torch.Tensor | None = None,
):
    """One shuffled epoch of (features, future) mini-batches, (features, future, weight) when per-scene
    ``weight (N,)`` is given; the order is seeded by (seed, epoch)."""
    g = torch.Generator().manual_seed(seed * 100003 + epoch)
    order = torch.randperm(future.shape[0], generator=g)
    for i in range(0, len(order) - batch_size + 1, batch_size):  # drop the ragged tail
        idx = order[i : i + batch_size]
        if weight is None:
            yield feats.index(idx).to(device), future[idx].to(device)
        else:
            yield feats.index(idx).to(device), future[idx].to(device), weight[idx].to(device)


def copycat_weights(future: torch.Tensor, velocity: torch.Tensor, strength: float, cap: float = 3.0) -> torch.Tensor:
    """Per-scene loss weights ``(N,)`` (mean 1) against the copycat failure.

    ``future (N, T, 3)`` the expert's plans and ``velocity (N, 2)`` the ego's t0 velocity, ego frame.
    ``d_i`` is the mean distance over the plan between the expert's poses and the constant-velocity
    extrapolation ``v * t``: what a planner that only extrapolates the ego's own motion (its history,
    its speed) would output. ``w_i = 1 + strength * min(d_i / mean(d), cap)``, then divided by its mean.

    Why this lever: a planner that copies the ego's own motion gets most scenes nearly right (the
    expert mostly keeps going), so the plain mean loss rewards the copycat shortcut and under-trains
    the few scenes where the expert brakes, turns or corrects, which are the ones closed-loop drift
    needs. Up-weighting the samples a history-only predictor gets wrong is keyframe-focused imitation
    (Wen et al., "Keyframe-Focused Visual Imitation Learning", ICML 2021, weighting by a copycat
    model's action-prediction error); constant velocity stands in for the copycat model here (cheap,
    exact, no second training). It changes no input and no architecture, so it combines with the
    history / state dropout and with perturbed starts.
    """
    t = torch.arange(1, future.shape[1] + 1, dtype=future.dtype) * 0.5
    cv = velocity[:, None, :2].to(future.dtype) * t[None, :, None]
    d = (future[..., :2] - cv).norm(dim=-1).mean(1)
    ratio = (d / d.mean().clamp_min(1e-6)).clamp(max=cap)
    w = 1.0 + strength * ratio
    return w / w.mean()


@torch.no_grad()
def ade_fde(
    model: H.HMEF,
    feats: H.HMEFFeatures,
    future: torch.Tensor,
    steps: int | None = None,
    seed: int = 0,
    batch_size: int = 256,
) -> dict[str, float]:
    """Mean L2 displacement over the plan (ADE) and at its end (FDE), ODE sampling with seeded noise,
    plus the held-out denoising loss and fused MSE."""
    g = torch.Generator().manual_seed(seed)
    err = []
    for i in range(0, future.shape[0], batch_size):
        f = feats.index(slice(i, i + batch_size))
        noise = torch.randn((f.batch_size, *model.noise_shape()), generator=g)
        traj, _ = model.sample_from_condition(model.encode_condition(f), noise.to(future.device), steps)
        err.append((traj[..., :2] - future[i : i + batch_size, :, :2]).norm(dim=-1))
    e = torch.cat(err)
    out = {"ade": float(e.mean()), "fde": float(e[:, -1].mean())}
    # held-out denoising loss at seeded τ / ε (watch for over-fitting: the tiny splits are small)
    losses = [
        model.loss(feats.index(slice(i, i + batch_size)), future[i : i + batch_size], generator=g)
        for i in range(0, future.shape[0], batch_size)
    ]
    w = [min(batch_size, future.shape[0] - i) for i in range(0, future.shape[0], batch_size)]
    for k in ("loss_diff", "fused_mse"):
        out[k] = sum(float(l[k]) * n for l, n in zip(losses, w)) / sum(w)
    return out


# ============================================================================================ the job
def load_frozen(cfg: Stage3Config):
    """The frozen Stage 2 VLM and teachers (imported here: they belong to the Stage 2 engineer)."""
    vlm = ExpertVLM.from_checkpoint(find_checkpoint(cfg.stage2), device=cfg.device)
    teachers = Teachers.from_checkpoint(find_checkpoint(cfg.teachers), device=cfg.device)
    for m in (vlm, teachers):
        if isinstance(m, torch.nn.Module):
            m.eval().requires_grad_(False)
    return vlm, teachers


def train(cfg: Stage3Config, vlm: Any = None, teachers: Any = None) -> dict[str, Any]:
    """Run the Stage 3 job; ``vlm`` / ``teachers`` may be passed in (tests), else loaded from cfg."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.optim.seed)
    cfg.data, cfg.stage2, cfg.teachers = cfg.data.resolve(), cfg.stage2.resolve(), cfg.teachers.resolve()
    if vlm is None or teachers is None:
        vlm, teachers = load_frozen(cfg)
    train_scenes = load_scenes(cfg.data, "train", cfg.subset, limit=cfg.limit_train or None)
    val_scenes = load_scenes(cfg.data, "val", "all", limit=cfg.limit_val or None)  # data without val: no eval
    if len(train_scenes) < 1:
        raise ValueError(f"{cfg.data}: no training scenes")
    feat_dir = cfg.run_dir / "features"
    clean_stale_tmp(feat_dir)
    f_train = cached_features(
        feat_dir / "train.safetensors", train_scenes, vlm, teachers, cfg, "stage3 features (train)"
    )
    y_train = torch.stack([torch.from_numpy(s.future) for s in train_scenes]).float()
    f_val = y_val = None
    if val_scenes:
        f_val = cached_features(feat_dir / "val.safetensors", val_scenes, vlm, teachers, cfg, "stage3 features (val)")
        y_val = torch.stack([torch.from_numpy(s.future) for s in val_scenes]).float()

    dims = H.input_dims(f_train)
    model = H.HMEF(cfg.model, dims).to(cfg.device)
    model.normalizer.fit(y_train, per_step=cfg.model.norm_per_step, margin=cfg.model.norm_margin)
    trainer = Trainer(
        model,
        cfg.optim,
        cfg.run_dir,
        stage=STAGE,
        config={"stage3": cfg, "inputs": dims},
        parent=[find_checkpoint(cfg.stage2), find_checkpoint(cfg.teachers)],
    )  # both, sha-checked
    bs = min(cfg.optim.batch_size, len(train_scenes))
    eval_fn = (lambda: ade_fde(model, f_val.to(cfg.device), y_val.to(cfg.device))) if f_val is not None else None
    w_train = None
    if cfg.copycat_weight > 0:
        v_train = torch.stack([torch.from_numpy(s.velocity) for s in train_scenes]).float()
        w_train = copycat_weights(y_train, v_train, cfg.copycat_weight, cfg.copycat_cap)
    metrics = trainer.fit(
        (lambda b: model.loss(*b)) if w_train is None else (lambda b: model.loss(b[0], b[1], weight=b[2])),
        lambda epoch: feature_batches(f_train, y_train, bs, cfg.optim.seed, epoch, cfg.device, w_train),
        eval_fn=eval_fn,
        eval_every=cfg.eval_every,
        desc="stage3 HMEF",
    )
    alpha = model.alpha_dict()
    atomic_write_json(
        cfg.run_dir / "alpha.json",
        {
            "alpha": alpha,
            "experts": list(model.experts),
            "paper": {"dyn": 0.35, "sem": 0.19, "geo": 0.15, "traj": 0.31},
        },
    )
    summary = {
        "step": trainer.step,
        "metrics": metrics,
        "alpha": alpha,
        "inputs": to_jsonable(dims),
        "n_train": len(train_scenes),
        **({"n_train_perturbed": n_pert} if (n_pert := sum(s.perturbed for s in train_scenes)) else {}),
        "n_val": len(val_scenes),
        "n_params": sum(p.numel() for p in model.parameters()),
        "checkpoint": str(trainer.ckpt_dir),
    }
    atomic_write_json(cfg.run_dir / "summary.json", summary)
    return summary


PRESETS = {"tiny": tiny, "full": full}


def run(cfg: Stage3Config) -> dict[str, Any]:
    """Train Stage 3 (:func:`train`) and print its summary line; returns the summary."""
    summary = train(cfg)
    a = ", ".join(f"{k} {v:.3f}" for k, v in summary["alpha"].items())
    m = summary["metrics"]
    print(
        f"stage3 done at step {summary['step']}: loss {m.get('loss', float('nan')):.4f}, "
        f"val ADE {m.get('eval/ade', float('nan')):.3f} m, FDE {m.get('eval/fde', float('nan')):.3f} m"
    )
    print(f"learned fusion weights α: {a}  (paper: dyn 0.35, sem 0.19, geo 0.15, traj 0.31)")
    print(f"checkpoint: {summary['checkpoint']}")
    return summary


def main(argv: list[str] | None = None) -> int:
    cfg = cli(
        PRESETS,
        argv,
        prog="coworld-rl pretrain stage3",
        description="Train the HMEF diffusion planner (Stage 3) on the frozen Stage 2 model.",
    )
    run(cfg)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
