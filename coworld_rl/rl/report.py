"""``coworld-rl rl-report``: w/o RL → w/ RL over several RL seeds, with a paired bootstrap interval.

Each ``coworld-rl rl`` run writes ``OUT/rl/per_scene.json`` (per-scene rows of the deterministic
planner before and after RL, on one evaluation split). Given the runs of several RL seeds from the
same Stage 3 checkpoint::

    coworld-rl rl-report runs/seed0 runs/seed1 runs/seed2 [--out report.json]

prints, for PDMS and every sub-metric, the "w/o RL" value (identical across seeds: same planner,
same noise) and the "w/ RL" mean ± std over seeds, plus the paired bootstrap 95 % interval of the
per-scene PDMS difference (w/ − w/o, averaged over seeds per scene), resampling whole episodes
(scenes of one episode are correlated; :func:`coworld_rl.stats.cluster_bootstrap_ci`),
and the same interval per seed.
"""

from __future__ import annotations

import argparse
import json
import statistics
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from coworld_rl.data import atomic_write_json
from coworld_rl.stats import RESAMPLES, SEED, cluster_bootstrap_ci

METRICS = ("pdms", "nc", "dac", "ddc", "ttc", "ep", "comfort", "epdms")


def paired_difference(
    before: Sequence[float],
    after: Sequence[float],
    clusters: Sequence,
    resamples: int = RESAMPLES,
    seed: int = SEED,
    level: float = 0.95,
) -> dict[str, float]:
    """Mean of ``after − before`` (paired per scene) and its cluster-bootstrap interval:
    ``{"mean", "lo", "hi", "positive_fraction"}`` (positive_fraction: scenes that improved, ties half)."""
    a, b = np.asarray(after, float), np.asarray(before, float)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired_difference: before {b.shape} and after {a.shape} must be 1-D of one length")
    d = a - b
    lo, hi = cluster_bootstrap_ci(d, clusters, resamples, seed, level)
    return {
        "mean": float(d.mean()),
        "lo": lo,
        "hi": hi,
        "positive_fraction": float((d > 0).mean() + 0.5 * (d == 0).mean()),
    }


def load_run(path: Path | str) -> dict:
    """``per_scene.json`` of a run folder (``OUT`` or ``OUT/rl``)."""
    path = Path(path)
    f = next((p for p in (path / "rl" / "per_scene.json", path / "per_scene.json") if p.is_file()), None)
    if f is None:
        raise FileNotFoundError(f"rl-report: no per_scene.json under {path} (run coworld-rl rl first)")
    return json.loads(f.read_text())


def seed_report(runs: Sequence[dict], metrics: Sequence[str] = METRICS) -> dict:
    """Aggregate the per-scene rows of several RL seeds (same scenes, same Stage 3 planner)."""
    if not runs:
        raise ValueError("rl-report: no runs")
    ids = runs[0]["scene_id"]
    for i, r in enumerate(runs[1:], 1):
        if r["scene_id"] != ids:
            raise ValueError(f"rl-report: run {i} scored other scenes than run 0 (different split or limit)")
    clusters = [str(s) for s in runs[0]["seed"]]
    col = lambda rows, k: np.asarray([row[k] for row in rows], float)  # noqa: E731
    out = {"seeds": len(runs), "scenes": len(ids), "metrics": {}}
    for k in metrics:
        before = [float(col(r["before"], k).mean()) for r in runs]
        after = [float(col(r["after"], k).mean()) for r in runs]
        out["metrics"][k] = {
            "before": statistics.fmean(before),
            "before_std": statistics.pstdev(before),
            "after_mean": statistics.fmean(after),
            "after_std": statistics.stdev(after) if len(after) > 1 else 0.0,
            "after_per_seed": after,
        }
    before = np.mean([col(r["before"], "pdms") for r in runs], 0)
    after = np.mean([col(r["after"], "pdms") for r in runs], 0)
    out["pdms_difference"] = paired_difference(before, after, clusters)
    out["pdms_difference_per_seed"] = [
        paired_difference(col(r["before"], "pdms"), col(r["after"], "pdms"), clusters) for r in runs
    ]
    return out


def render(report: dict) -> str:
    """Markdown: one row per metric (×100), then the PDMS interval."""
    lines = [
        f"RL seeds: {report['seeds']}, scenes: {report['scenes']}",
        "",
        "| metric | w/o RL | w/ RL (mean ± std over seeds) | per seed | Δ |",
        "|---|---|---|---|---|",
    ]
    for k, m in report["metrics"].items():
        per = ", ".join(f"{100 * v:.1f}" for v in m["after_per_seed"])
        lines.append(
            f"| {k} | {100 * m['before']:.1f} | {100 * m['after_mean']:.1f} ± {100 * m['after_std']:.1f} | {per} | "
            f"{100 * (m['after_mean'] - m['before']):+.1f} |"
        )
    d = report["pdms_difference"]
    lines += [
        "",
        f"PDMS difference (w/ − w/o, per scene, seed-averaged): {100 * d['mean']:+.2f} "
        f"[{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}] (95 % episode-clustered paired bootstrap); "
        f"scenes improved: {100 * d['positive_fraction']:.0f} %",
    ]
    lines += [
        f"  seed {i}: {100 * s['mean']:+.2f} [{100 * s['lo']:+.2f}, {100 * s['hi']:+.2f}]"
        for i, s in enumerate(report["pdms_difference_per_seed"])
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="coworld-rl rl-report", description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", help="run folders of coworld-rl rl (one per RL seed)")
    ap.add_argument("--out", default="", help="also write the report as JSON here")
    args = ap.parse_args(argv)
    report = seed_report([load_run(p) for p in args.runs])
    text = render(report)
    print(text)
    if args.out:
        atomic_write_json(Path(args.out), report)
    return 0


__all__ = ["METRICS", "load_run", "paired_difference", "render", "seed_report"]


if __name__ == "__main__":
    raise SystemExit(main())
