"""Episode-clustered bootstrap intervals over test scenes and training seeds (the project's one statistics module).

Scenes cut from one episode share its traffic and its expert, so they are correlated: resampling scenes one by
one understates the spread. Every interval here resamples whole **clusters** (episodes) with replacement,
optionally within **strata** (scenario families keep their episode counts), and optionally the **training
seeds** too (with 2-3 seeds a CPU can afford, the models are a sample as much as the scenes are). The replicate
statistic is the per-scene mean of the resample: per seed, the drawn clusters' summed scores over their scene
count; then the mean over the drawn seeds. The interval is the percentile interval of the replicates.

Paired differences resample the same clusters for both arms (a paired design over scenes); their seeds are
drawn per arm, or once for both when seed ``s`` of each arm is the same trained model.

Users: ``eval``'s ``pdms_ci95`` (:func:`cluster_bootstrap_ci`), ``sweep`` / ``ablate`` tables
(:mod:`coworld_rl.workflows.stats`), the closed-loop CL-score intervals (:mod:`coworld_rl.eval.closed_loop`,
episodes within families) and ``rl-report`` (:mod:`coworld_rl.rl.report`).

Why not rliable's stratified bootstrap: it resamples runs independently within each task (and, optionally, the
tasks one by one), so it neither keeps a seed's model the same across all scenes nor draws the scenes of one
episode together; and its headline IQM drops the tails, where the failures (collisions, score 0) are.

Shapes (letters local to the statistics code, which has no agents or 10 Hz states: R replicates, S training
seeds, N scenes or episodes, C clusters):

* ``x (S, N)``: one metric per seed and scene; a ``(N,)`` vector is one seed.
* ``clusters (N,)``: the cluster (episode) key of each scene; None: each scene is its own cluster.
* ``strata (N,)``: a stratum (family) label per scene, constant within a cluster; None: one stratum.
* cluster draws ``(R, C')`` integer cluster ids (``C' = C``: each stratum draws as many clusters as it has);
  seed draws ``(R, S)`` integer seed indices.

Every function is pure numpy and deterministic for a given generator. The generator calls are part of the
contract (they fix the numbers of every table): a stratum of ``n`` clusters is drawn by one
``rng.integers(0, n, (R, n))``, the strata in order of first appearance; seeds by one
``rng.integers(0, S, (R, S))`` (which consumes nothing for ``S == 1``).
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any, Literal

import numpy as np

RESAMPLES = 2000
"""Bootstrap replicates used by ``eval``."""
SEED = 0
"""Seed of ``eval``'s resampling generator (the interval is reproducible)."""
LEVEL = 0.95
"""Default confidence level of the percentile intervals."""

Reduce = Literal["gather", "matmul"]


def episode_key(row: Mapping[str, Any]) -> str:
    """The episode a scene row comes from (its ``seed``; parsed from the ``scene_id`` for older rows)."""
    if row.get("seed") not in (None, ""):
        return str(int(float(row["seed"])))
    m = re.search(r"-s(\d+)-e\d+-t", str(row["scene_id"]))
    return m.group(1) if m else str(row["scene_id"])


def cluster_index(clusters: Sequence[Any]) -> np.ndarray:
    """``(N,)`` integer ids ``0..C-1`` of the distinct cluster keys (compared as strings, ids in sorted key order)."""
    return np.unique(np.asarray([str(c) for c in clusters]), return_inverse=True)[1].reshape(-1)


def cluster_ids(clusters: Sequence[Any] | None, n: int) -> np.ndarray:
    """``(N,)`` cluster ids of ``n`` scenes: :func:`cluster_index` of ``clusters``, or ``arange(n)`` for None."""
    if clusters is None:
        return np.arange(n)
    if len(clusters) != n:
        raise ValueError(f"stats: {len(clusters)} cluster keys for {n} scenes")
    return cluster_index(clusters)


def _as_matrix(x: Any, name: str = "x") -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.ndim == 1:
        x = x[None]
    if x.ndim != 2 or x.shape[0] < 1:
        raise ValueError(f"stats: {name} must be (N,) or (S, N) with S >= 1, got shape {x.shape}")
    return x


def cluster_strata(ids: np.ndarray, strata: Sequence[Any] | None) -> np.ndarray | None:
    """``(C,)`` stratum label of each cluster from the per-scene ``strata (N,)`` (None stays None); a cluster
    whose scenes carry different labels is an error."""
    if strata is None:
        return None
    labels = np.asarray([str(s) for s in strata])
    if len(labels) != len(ids):
        raise ValueError(f"stats: {len(labels)} stratum labels for {len(ids)} scenes")
    n = int(ids.max()) + 1 if len(ids) else 0
    out = np.empty(n, dtype=labels.dtype)
    out[ids] = labels
    if (out[ids] != labels).any():
        raise ValueError("stats: a cluster's scenes lie in different strata (a cluster must sit in one stratum)")
    return out


def draw_clusters(
    rng: np.random.Generator, n_clusters: int, reps: int, strata: Sequence[Any] | None = None
) -> np.ndarray:
    """``(R, C)`` cluster ids drawn with replacement, ``R = reps``.

    ``strata (C,)``: a label per cluster; each stratum's clusters are drawn among themselves, as many as it has
    (its weight is kept), the strata in order of first appearance and the columns grouped by stratum.
    Without strata this is one ``rng.integers(0, C, (R, C))``.
    """
    if n_clusters < 1 or reps < 1:
        raise ValueError(f"stats: need >= 1 cluster and >= 1 replicate, got {n_clusters}, {reps}")
    if strata is None:
        return rng.integers(0, n_clusters, (reps, n_clusters))
    labels = np.asarray([str(s) for s in strata])
    if len(labels) != n_clusters:
        raise ValueError(f"stats: {len(labels)} stratum labels for {n_clusters} clusters")
    cols = []
    for f in dict.fromkeys(labels):
        members = np.flatnonzero(labels == f)
        cols.append(members[rng.integers(0, len(members), (reps, len(members)))])
    return np.concatenate(cols, axis=1)


def draw_seeds(rng: np.random.Generator, n_seeds: int, reps: int) -> np.ndarray:
    """``(R, S)`` training-seed indices drawn with replacement (one ``rng.integers``; none consumed for S = 1)."""
    if n_seeds < 1:
        raise ValueError(f"stats: need >= 1 seed, got {n_seeds}")
    return rng.integers(0, n_seeds, (reps, n_seeds))


def seed_means(x: Any, draw: np.ndarray, ids: np.ndarray | None = None, reduce: Reduce = "gather") -> np.ndarray:
    """``(S, R)`` per-seed resample means of ``x (S, N)`` for cluster draws ``draw (R, C')`` of the clusters
    ``ids (N,)`` (None: each scene its own cluster): the drawn clusters' score sums over their scene counts.

    ``reduce`` only changes the float summation order of that one estimator: ``gather`` adds the drawn clusters
    in draw order (exact and BLAS-independent); ``matmul`` multiplies per-scene draw counts into the scores
    (one BLAS product; ``sweep`` / ``ablate`` tables are computed this way, kept so their rows stay the same).
    """
    x = _as_matrix(x)
    if reduce == "gather":
        if ids is None:
            sums, counts = x, np.ones(x.shape[1])
        else:
            n = int(ids.max()) + 1
            sums = np.stack([np.bincount(ids, weights=row, minlength=n) for row in x])
            counts = np.bincount(ids, minlength=n).astype(float)
        return sums[:, draw].sum(-1) / counts[draw].sum(-1)
    if reduce == "matmul":
        ids = np.arange(x.shape[1]) if ids is None else ids
        reps, n = draw.shape[0], int(ids.max()) + 1
        counts = np.zeros((reps, n))
        np.add.at(counts, (np.arange(reps)[:, None], draw), 1.0)
        weights = counts[:, ids]  # (R, N): how often each scene's cluster was drawn
        return (x @ weights.T) / weights.sum(1)
    raise ValueError(f"stats: reduce must be 'gather' or 'matmul', got {reduce!r}")


def pool_seeds(per_seed: np.ndarray, seed_draw: np.ndarray | None = None) -> np.ndarray:
    """``(R,)`` replicates from ``per_seed (S, R)``: the mean over the drawn seeds ``seed_draw (R, S)``, or over
    all seeds (fixed seeds) when None."""
    if seed_draw is None:
        return per_seed.mean(0)
    return per_seed[seed_draw, np.arange(per_seed.shape[1])[:, None]].mean(-1)


def replicates(
    x: Any,
    draw: np.ndarray,
    ids: np.ndarray | None = None,
    seed_draw: np.ndarray | None = None,
    reduce: Reduce = "gather",
) -> np.ndarray:
    """``(R,)`` bootstrap replicates of the mean of ``x (S, N)``: :func:`seed_means` then :func:`pool_seeds`."""
    return pool_seeds(seed_means(x, draw, ids, reduce), seed_draw)


def interval(reps: np.ndarray, level: float = LEVEL) -> tuple[float, float]:
    """Percentile interval ``(lo, hi)`` of the replicates ``reps (R,)`` at ``level`` (numpy's linear quantiles)."""
    if not 0 < level < 1:
        raise ValueError(f"stats: level must be in (0, 1), got {level}")
    q = (1 - level) / 2
    return float(np.quantile(reps, q)), float(np.quantile(reps, 1 - q))


def bootstrap_replicates(
    x: Any,
    clusters: Sequence[Any] | None = None,
    strata: Sequence[Any] | None = None,
    reps: int = RESAMPLES,
    rng: np.random.Generator | int = SEED,
    resample_seeds: bool = True,
    seed_rng: np.random.Generator | None = None,
    reduce: Reduce = "gather",
) -> np.ndarray:
    """``(R,)`` replicates of the mean of ``x (S, N)``: the clusters drawn first (within ``strata``), then, when
    ``resample_seeds``, the seeds from ``seed_rng`` (default: the same generator, after the clusters).
    ``rng``: a generator or a seed for ``numpy.random.default_rng``."""
    x = _as_matrix(x)
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    ids = cluster_ids(clusters, x.shape[1])
    draw = draw_clusters(rng, int(ids.max()) + 1, reps, cluster_strata(ids, strata))
    seeds = draw_seeds(seed_rng or rng, x.shape[0], reps) if resample_seeds else None
    return replicates(x, draw, None if clusters is None else ids, seeds, reduce)


def bootstrap_ci(
    x: Any,
    clusters: Sequence[Any] | None = None,
    strata: Sequence[Any] | None = None,
    reps: int = RESAMPLES,
    rng: np.random.Generator | int = SEED,
    level: float = LEVEL,
    resample_seeds: bool = True,
    seed_rng: np.random.Generator | None = None,
    reduce: Reduce = "gather",
) -> tuple[float, float]:
    """Percentile interval ``(lo, hi)`` of the mean of ``x (S, N)`` (:func:`bootstrap_replicates`)."""
    return interval(bootstrap_replicates(x, clusters, strata, reps, rng, resample_seeds, seed_rng, reduce), level)


def paired_replicates(
    a: Any,
    b: Any,
    clusters: Sequence[Any] | None = None,
    strata: Sequence[Any] | None = None,
    reps: int = RESAMPLES,
    rng: np.random.Generator | int = SEED,
    paired_seeds: bool = False,
    resample_seeds: bool = True,
    reduce: Reduce = "gather",
) -> np.ndarray:
    """``(R,)`` replicates of ``mean(b) - mean(a)`` for ``a (Sa, N)`` and ``b (Sb, N)`` on the same scenes: the
    same cluster draw for both; then ``a``'s seeds, then ``b``'s (or ``a``'s again when ``paired_seeds``: seed
    ``s`` of both arms is one trained model), all from the one generator."""
    a, b = _as_matrix(a, "a"), _as_matrix(b, "b")
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"stats: the arms score different scene counts ({a.shape[1]} vs {b.shape[1]})")
    if paired_seeds and a.shape[0] != b.shape[0]:
        raise ValueError(f"stats: paired seeds need equal seed counts ({a.shape[0]} vs {b.shape[0]})")
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    ids = cluster_ids(clusters, a.shape[1])
    draw = draw_clusters(rng, int(ids.max()) + 1, reps, cluster_strata(ids, strata))
    sa = sb = None
    if resample_seeds:
        sa = draw_seeds(rng, a.shape[0], reps)
        sb = sa if paired_seeds else draw_seeds(rng, b.shape[0], reps)
    ids = None if clusters is None else ids
    return replicates(b, draw, ids, sb, reduce) - replicates(a, draw, ids, sa, reduce)


def paired_difference_ci(
    a: Any,
    b: Any,
    clusters: Sequence[Any] | None = None,
    strata: Sequence[Any] | None = None,
    reps: int = RESAMPLES,
    rng: np.random.Generator | int = SEED,
    level: float = LEVEL,
    paired_seeds: bool = False,
    resample_seeds: bool = True,
    reduce: Reduce = "gather",
) -> dict[str, float | bool]:
    """``{"diff", "lo", "hi", "outside"}`` of ``mean(b) - mean(a)`` (:func:`paired_replicates`); ``outside``:
    0 lies outside the interval."""
    rep = paired_replicates(a, b, clusters, strata, reps, rng, paired_seeds, resample_seeds, reduce)
    lo, hi = interval(rep, level)
    diff = float(_as_matrix(b).mean(1).mean() - _as_matrix(a).mean(1).mean())
    return {"diff": diff, "lo": lo, "hi": hi, "outside": bool(lo > 0 or hi < 0)}


def cluster_bootstrap_ci(
    values: Sequence[float],
    clusters: Sequence[Any],
    resamples: int = RESAMPLES,
    seed: int = SEED,
    level: float = LEVEL,
) -> tuple[float, float]:
    """Percentile interval ``(lo, hi)`` of the mean of ``values (N,)``, resampling the distinct ``clusters (N,)``
    (episode keys) with replacement ``resamples`` times (``default_rng(seed)``). One scene per cluster is the
    ordinary scene bootstrap. NaN for no values. (``eval``'s ``pdms_ci95``.)"""
    v = np.asarray(values, float)
    if v.ndim != 1 or len(v) != len(clusters):
        raise ValueError(
            f"cluster_bootstrap_ci: values {v.shape} and clusters ({len(clusters)},) must be 1-D of one length"
        )
    if not 0 < level < 1 or resamples < 1:
        raise ValueError(f"cluster_bootstrap_ci: level in (0, 1) and resamples >= 1, got {level}, {resamples}")
    if len(v) == 0:
        return float("nan"), float("nan")
    return bootstrap_ci(v, list(clusters), reps=resamples, rng=seed, level=level)


__all__ = [
    "LEVEL",
    "RESAMPLES",
    "SEED",
    "bootstrap_ci",
    "bootstrap_replicates",
    "cluster_bootstrap_ci",
    "cluster_ids",
    "cluster_index",
    "cluster_strata",
    "draw_clusters",
    "draw_seeds",
    "episode_key",
    "interval",
    "paired_difference_ci",
    "paired_replicates",
    "pool_seeds",
    "replicates",
    "seed_means",
]
