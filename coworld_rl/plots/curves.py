"""Training curves from ``metrics.jsonl``: losses of every supervised stage, reward and sub-metrics of RL."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from coworld_rl.plots.style import COLORS, plt, save
from coworld_rl.runlog import read_metrics

RL_PARTS = ("rollout/pdms", "rollout/nc", "rollout/dac", "rollout/ttc", "rollout/ep", "rollout/comfort")


def _series(rows: Sequence[dict], key: str) -> tuple[list[int], list[float]]:
    pts = [(r["step"], r[key]) for r in rows if isinstance(r.get(key), (int, float))]
    return [p[0] for p in pts], [float(p[1]) for p in pts]


def _panel(ax, rows, keys, title: str, log: bool = False, xlabel: str = "step") -> bool:
    drawn = False
    for i, k in enumerate(keys):
        x, y = _series(rows, k)
        if len(x) < 1:
            continue
        ax.plot(
            x, y, marker="." if len(x) < 30 else None, lw=1.2, label=k.split("/")[-1], color=COLORS[i % len(COLORS)]
        )
        drawn = True
    if drawn:
        if log and all(v > 0 for k in keys for v in _series(rows, k)[1]):
            ax.set_yscale("log")
        ax.set_title(title)
        ax.set_xlabel(xlabel)
        ax.legend(fontsize=7, ncol=2)
    return drawn


def stage_panels(rows: Sequence[dict], stage: str) -> list[tuple[list[str], str, bool]]:
    """(keys, title, log-y) per panel of one stage's metrics rows."""
    keys = sorted({k for r in rows for k, v in r.items() if isinstance(v, (int, float)) and k not in ("step", "time")})
    if stage == "rl" or any(k.startswith("rollout/") for k in keys):
        train_losses = [k for k in keys if k.startswith("train/loss_")]
        diag = [
            k
            for k in keys
            if k in ("train/approx_kl", "train/clip_fraction", "train/grad_norm", "rollout/endpoint_spread_m")
        ]
        return [
            (["rollout/reward", "rollout/reward_best_of_g"], "RL reward per iteration", False),
            ([k for k in RL_PARTS if k in keys], "RL sub-metrics of the samples", False),
            (train_losses, "RL loss terms", False),
            (diag, "RL diagnostics", True),
        ]
    losses = [k for k in keys if k.split("/")[-1] == "loss" or k.split("/")[-1].startswith("loss_")]
    evals = [k for k in keys if k.startswith("eval/") and not k.startswith(("eval/before_", "eval/after_"))]
    return [(losses, f"{stage}: training losses", True), (evals, f"{stage}: held-out metrics", False)]


def training_curves(stage_dir: Path | str, path: Path | str, stage: str | None = None) -> Path | None:
    """One PNG of a stage run folder's ``metrics.jsonl`` (None when it has nothing to draw)."""
    stage_dir = Path(stage_dir)
    if not (stage_dir / "metrics.jsonl").is_file():
        return None
    rows = read_metrics(stage_dir)
    stage = stage or stage_dir.name
    panels = [p for p in stage_panels(rows, stage) if p[0]]
    if not panels or not rows:
        return None
    fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 3.2), squeeze=False)
    xlabel = "iteration" if any(k.startswith("rollout/") for r in rows for k in r) else "step"
    drawn = [_panel(ax, rows, keys, title, log, xlabel) for ax, (keys, title, log) in zip(axes[0], panels)]
    if not any(drawn):
        plt.close(fig)
        return None
    fig.suptitle(f"{stage_dir}", fontsize=8, y=1.02)
    return save(fig, path)
