"""Episode-clustered bootstrap of a per-scene mean (the ``pdms_ci95`` of every ``summary.json``).

Scenes cut from one episode share its traffic and its expert, so they are correlated: resampling
scenes one by one understates the spread. :func:`cluster_bootstrap_ci` resamples whole episodes
with replacement and recomputes the per-scene mean of each resample (sum of the drawn episodes'
scene scores / their scene count), then takes the percentile interval.
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

RESAMPLES = 2000
"""Bootstrap resamples used by ``eval``."""
SEED = 0
"""Seed of the resampling generator used by ``eval`` (the interval is reproducible)."""


def episode_key(row: Mapping[str, Any]) -> str:
    """The episode a scene row comes from (its seed; parsed from the scene id for older rows)."""
    if row.get("seed") not in (None, ""):
        return str(int(float(row["seed"])))
    m = re.search(r"-s(\d+)-e\d+-t", str(row["scene_id"]))
    return m.group(1) if m else str(row["scene_id"])


def cluster_index(clusters: Sequence[Any]) -> np.ndarray:
    """``(M,)`` integer ids 0..n-1 of the distinct cluster keys (compared as strings)."""
    return np.unique(np.asarray([str(c) for c in clusters]), return_inverse=True)[1].reshape(-1)


def cluster_bootstrap_ci(
    values: Sequence[float], clusters: Sequence[Any], resamples: int = RESAMPLES, seed: int = SEED, level: float = 0.95
) -> tuple[float, float]:
    """Percentile interval ``(lo, hi)`` of the mean of ``values (M,)``, resampling the distinct
    ``clusters (M,)`` (episode keys) with replacement ``resamples`` times (numpy generator ``seed``).

    With one scene per cluster this is the ordinary scene bootstrap. NaN for no values.
    """
    v = np.asarray(values, float)
    if v.ndim != 1 or len(v) != len(clusters):
        raise ValueError(
            f"cluster_bootstrap_ci: values {v.shape} and clusters ({len(clusters)},) must be 1-D of one length"
        )
    if not 0 < level < 1 or resamples < 1:
        raise ValueError(f"cluster_bootstrap_ci: level in (0, 1) and resamples >= 1, got {level}, {resamples}")
    if len(v) == 0:
        return float("nan"), float("nan")
    inv = cluster_index(clusters)
    n = int(inv.max()) + 1
    sums = np.bincount(inv, weights=v, minlength=n)
    counts = np.bincount(inv, minlength=n).astype(float)
    draw = np.random.default_rng(seed).integers(0, n, size=(resamples, n))  # (R, n) episode indices
    means = sums[draw].sum(1) / counts[draw].sum(1)
    q = (1 - level) / 2
    return float(np.quantile(means, q)), float(np.quantile(means, 1 - q))


__all__ = ["cluster_bootstrap_ci", "cluster_index", "episode_key", "RESAMPLES", "SEED"]
