"""Seed-and-scene statistics for sweeps and ablations: mean ± std over training seeds and a
two-level bootstrap interval, computed by :mod:`coworld_rl.stats`.

Every replicate resamples the seeds (with replacement) *and* the test episodes (with replacement,
the same episodes for every seed and every row: a paired design), and takes the per-scene mean.
Rows without an episode key count each scene as its own episode. The 95 % interval is the
percentile interval of those replicates. A difference between two rows is called *outside the
interval* when the bootstrap interval of the difference (rows resampled independently over seeds,
paired over scenes) excludes 0.

Shapes: a row's scores are ``(S, N)`` — S training seeds × N test scenes, one metric; ``clusters``
is ``(N,)``, the episode key of each scene.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from coworld_rl.rewards.scorer import METRIC_LABELS
from coworld_rl.stats import bootstrap_ci, cluster_ids, episode_key, paired_difference_ci

METRICS = ("nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms", "lk", "hc", "ec", "epdms")
"""Sub-metrics reported per row (the scorer's names; ``summary.json`` keys)."""
LABELS = METRIC_LABELS


def score_matrix(runs: Sequence[Sequence[Mapping]], key: str) -> np.ndarray:
    """``(S, N)`` scores of ``key`` from per-seed lists of per-scene rows, aligned by ``scene_id``."""
    if not runs:
        raise ValueError("score_matrix: no runs")
    ids = [r["scene_id"] for r in runs[0]]
    out = np.empty((len(runs), len(ids)))
    for s, rows in enumerate(runs):
        by_id = {r["scene_id"]: float(r[key]) for r in rows}
        missing = [i for i in ids if i not in by_id]
        if missing:
            raise ValueError(f"score_matrix: seed {s} lacks scenes {missing[:3]} (runs must score the same scenes)")
        out[s] = [by_id[i] for i in ids]
    return out


def row_stats(x: np.ndarray, reps: int = 2000, seed: int = 0, level: float = 0.95, clusters=None) -> dict[str, float]:
    """``{mean, std, lo, hi, n_seeds, n_scenes, n_episodes}`` of one row's ``(S, N)`` scores (``clusters (N,)``
    episode keys, None: one per scene); std over the seeds' means (ddof 1). The interval resamples the episodes,
    then the seeds, from ``default_rng(seed)`` (:func:`coworld_rl.stats.bootstrap_ci`)."""
    x = np.atleast_2d(np.asarray(x, dtype=float))
    ids = cluster_ids(clusters, x.shape[1])
    lo, hi = bootstrap_ci(x, clusters, reps=reps, rng=seed, level=level, reduce="matmul")
    per_seed = x.mean(1)
    return {
        "mean": float(per_seed.mean()),
        "std": float(per_seed.std(ddof=1)) if len(per_seed) > 1 else 0.0,
        "lo": lo,
        "hi": hi,
        "seeds": [float(v) for v in per_seed],
        "n_seeds": int(x.shape[0]),
        "n_scenes": int(x.shape[1]),
        "n_episodes": int(ids.max()) + 1,
    }


def diff_stats(
    a: np.ndarray,
    b: np.ndarray,
    reps: int = 2000,
    seed: int = 0,
    level: float = 0.95,
    paired_seeds: bool = False,
    clusters=None,
) -> dict[str, float]:
    """Interval of ``mean(b) - mean(a)``: episodes (``clusters``) paired; seeds resampled per row, or together when
    ``paired_seeds`` (both rows are the same trained models, e.g. one Stage 3 at 5 and 10 steps).
    ``outside`` = 0 not in it (:func:`coworld_rl.stats.paired_difference_ci`)."""
    return paired_difference_ci(
        a, b, clusters, reps=reps, rng=seed, level=level, paired_seeds=paired_seeds, reduce="matmul"
    )


def table_stats(
    rows: Mapping[str, Sequence[Sequence[Mapping]]],
    metrics: Sequence[str] = METRICS,
    reps: int = 2000,
    seed: int = 0,
    compare: str = "pdms",
    paired_seeds: bool = False,
    against: str | None = None,
) -> dict:
    """Stats of every row and metric, plus adjacent-row differences of ``compare``, or every row's
    difference from the row named ``against`` (rows above it: its difference from them; ``paired_seeds``:
    seed s of every row is the same trained model, see :func:`diff_stats`).

    ``rows``: name -> per-seed lists of per-scene rows (``scenes.csv`` dicts). Returns
    ``{"rows": {name: {metric: row_stats}}, "pairs": [{"a", "b", **diff_stats}]}``.
    """
    mats = {name: {k: score_matrix(runs, k) for k in metrics} for name, runs in rows.items()}
    first = next(iter(rows.values()))[0] if rows else []
    clusters = [episode_key(r) for r in first]  # score_matrix aligns every row to the first row's scene order
    out = {
        "rows": {n: {k: row_stats(m[k], reps, seed, clusters=clusters) for k in metrics} for n, m in mats.items()},
        "pairs": [],
    }
    names = list(rows)
    if against is not None and against not in rows:
        raise ValueError(f"table_stats: against={against!r} is not a row ({names})")
    if against is None:
        pairs = list(zip(names, names[1:]))
    else:  # rows above `against` lead to it, rows below are measured from it
        at = names.index(against)
        pairs = [(n, against) if i < at else (against, n) for i, n in enumerate(names) if n != against]
    for a, b in pairs:
        d = diff_stats(mats[a][compare], mats[b][compare], reps, seed, paired_seeds=paired_seeds, clusters=clusters)
        out["pairs"].append({"a": a, "b": b, "metric": compare, "paired_seeds": paired_seeds, **d})
    return out


def markdown_table(
    stats: dict,
    metrics: Sequence[str] = ("nc", "dac", "ttc", "comfort", "ep", "pdms", "epdms"),
    paper: Mapping[str, Mapping[str, float]] | None = None,
    title: str = "",
    split: str = "test",
) -> str:
    """Rows of ``mean ± std [lo, hi]`` x100, the paper's PDMS beside them, then the adjacent-pair verdicts."""
    paper = paper or {}
    head = ["row", "seeds"] + [LABELS[k] for k in metrics] + (["PDMS (paper)"] if paper else [])
    lines = ([f"{title}\n"] if title else []) + [
        "| " + " | ".join(head) + " |",
        "|---|---:|" + "---:|" * (len(head) - 2),
    ]
    for name, st in stats["rows"].items():
        cells = [name, str(st[metrics[0]]["n_seeds"])]
        for k in metrics:
            s = st[k]
            spread = f" ± {100 * s['std']:.1f}" if s["n_seeds"] > 1 else ""  # one seed has no seed spread
            cell = f"{100 * s['mean']:.1f}{spread} [{100 * s['lo']:.1f}, {100 * s['hi']:.1f}]"
            cells.append(f"**{cell}**" if k == "pdms" else cell)
        if paper:
            p = paper.get(name, {}).get("pdms")
            cells.append("" if p is None else f"{p:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    first = next(iter(stats["rows"].values()))[metrics[0]] if stats["rows"] else {}
    n, e = first.get("n_scenes", 0), first.get("n_episodes", first.get("n_scenes", 0))
    lines.append(
        f"\nValues x100 on {n} {split} scenes from {e} episodes: mean ± std over training seeds, [95 % bootstrap "
        "interval resampling seeds and whole episodes].\n"
    )
    for p in stats["pairs"]:
        verdict = "outside the interval (a real difference)" if p["outside"] else "inside the interval (not resolved)"
        lines.append(
            f"- {p['b']} vs {p['a']}: {LABELS.get(p['metric'], p['metric'])} {100 * p['diff']:+.1f} "
            f"[{100 * p['lo']:+.1f}, {100 * p['hi']:+.1f}], {verdict}"
        )
    return "\n".join(lines) + "\n"
