"""Geometry of :class:`~coworld_rl.envs.planning.PlanningEnv`'s reward parts: the ``ep`` part's
progress along the route's centreline (:class:`RouteLine`) and the ``ttc`` part's test of the
tracked plan against constant-velocity forecasts (:func:`plan_meets_forecast`). numpy on the
env's per-step sizes; the box test is the scorer's own."""

from __future__ import annotations

import math

import numpy as np

from coworld_rl.rewards.geometry import boxes_intersect, sat_axes
from coworld_rl.types import DT_SIM


def _polyline_progress(points: np.ndarray, cum: np.ndarray, p: np.ndarray, seg: np.ndarray | None = None) -> float:
    """Arclength of the projection of ``p (2,)`` on the polyline ``points (M, 2)`` (nearest segment,
    the first of equally near ones). ``seg``: the sorted indices of the segments to search (all when
    None); :class:`RouteLine` passes a superset of the nearest ones, which gives the same answer
    (every value below is per segment, so a subset's are the same doubles)."""
    a, b = (points[:-1], points[1:]) if seg is None else (points[seg], points[seg + 1])
    d = b - a
    ln2 = np.maximum((d * d).sum(1), 1e-12)
    t = np.clip(((p - a) * d).sum(1) / ln2, 0.0, 1.0)
    q = a + t[:, None] * d
    i = int(np.argmin(((q - p) ** 2).sum(1)))
    j = i if seg is None else int(seg[i])
    return float(cum[j] + t[i] * math.sqrt(ln2[i]))


class RouteLine:
    """The route's centreline (a polyline) and the exact progress of a point along it.

    Only the segments that can be the nearest are searched. The segments are cut into chunks of
    :attr:`CHUNK`, each inside a circle; a chunk's vertices lie within ``|p - centre| + radius`` of
    ``p`` and its segments no nearer than ``|p - centre| - radius``, so the nearest segment lies in
    a chunk whose lower bound is at most the smallest upper bound (1e-6 m of slack for rounding).
    A highway route holds ~2,000 segments; ~100 are searched."""

    CHUNK = 32
    MIN_CHUNKS = 32
    """Shorter routes (junctions, merges: < 1,024 segments) are searched whole, which costs no more."""

    def __init__(self, points: np.ndarray):
        self.points = points
        self.cum = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(points, axis=0).T))])
        n = len(points) - 1  # segments
        self.starts = np.arange(0, max(n, 0), self.CHUNK)
        centres, radii = [], []
        for s0 in self.starts:
            ends = points[s0 : min(s0 + self.CHUNK, n) + 1]  # the chunk's vertices
            c = 0.5 * (ends.min(0) + ends.max(0))
            centres.append(c)
            radii.append(float(np.hypot(*(ends - c).T).max()) + 1e-9)
        self.centres = np.asarray(centres, float).reshape(-1, 2)
        self.radii = np.asarray(radii, float)
        self.segments = [np.arange(s0, min(s0 + self.CHUNK, n)) for s0 in self.starts]

    def progress(self, p: np.ndarray) -> float:
        if len(self.starts) < self.MIN_CHUNKS:
            return _polyline_progress(self.points, self.cum, p)
        d = np.hypot(self.centres[:, 0] - p[0], self.centres[:, 1] - p[1])
        near = np.nonzero(d - self.radii <= (d + self.radii).min() + 1e-6)[0]
        seg = np.concatenate([self.segments[c] for c in near.tolist()])
        return _polyline_progress(self.points, self.cum, p, seg)


SAT_MARGIN = 1e-6
"""Metres: a box pair whose numpy separating-axis gap is farther than this from the scorer's
threshold is decided without the torch test (float64 rounding differs by ~1e-13 m here)."""


def _sat_gap(ex, ey, eh, el, ew, ax, ay, ah, al, aw) -> np.ndarray:
    """The scorer's separating-axis test (:func:`~coworld_rl.rewards.geometry.sat_axes`, box A =
    ego, box B = agent) in numpy float64, as a signed gap: the largest, over the four axes, of
    ``|projection| - bound``. The scorer calls a pair intersecting when every axis has
    ``|projection| <= bound``, i.e. when this gap is ``<= 0``."""
    gaps = [
        p - q for p, q in sat_axes(ax - ex, ay - ey, np.cos(eh), np.sin(eh), np.cos(ah), np.sin(ah), el, ew, al, aw)
    ]
    return np.maximum(np.maximum(gaps[0], gaps[1]), np.maximum(gaps[2], gaps[3]))


def plan_meets_forecast(
    ego: np.ndarray, length: float, width: float, agents: np.ndarray, velocity: np.ndarray, prefilter: bool = True
) -> bool:
    """Does the ego box at ``ego (n, 3)`` (centre poses at 0.1 ... n * 0.1 s, ego frame) overlap an
    agent ``agents (A, 5)`` moved at constant ``velocity (A, 2)`` from t0 at the same times?

    The answer is the scorer's box test (:func:`~coworld_rl.rewards.geometry.boxes_intersect`,
    torch). With ``prefilter`` two exact shortcuts decide first: no pair closer than the sum of the
    boxes' circumradii (a box lies inside that circle, so no pair can touch), then the same test
    in numpy, trusted where every pair's gap is farther than :data:`SAT_MARGIN` from the threshold
    (on either side; the torch test runs only on a closer call, so the answer is the same)."""
    t = np.arange(1, len(ego) + 1) * DT_SIM
    ax = agents[None, :, 0] + velocity[None, :, 0] * t[:, None]
    ay = agents[None, :, 1] + velocity[None, :, 1] * t[:, None]
    if prefilter:
        reach = 0.5 * (math.hypot(length, width) + np.hypot(agents[:, 3], agents[:, 4])) + 1e-6
        if not (np.hypot(ax - ego[:, None, 0], ay - ego[:, None, 1]) <= reach[None]).any():
            return False
        gap = _sat_gap(
            ego[:, None, 0],
            ego[:, None, 1],
            ego[:, None, 2],
            length,
            width,
            ax,
            ay,
            agents[None, :, 2],
            agents[None, :, 3],
            agents[None, :, 4],
        )
        if (gap < -SAT_MARGIN).any():
            return True
        if (gap > SAT_MARGIN).all():
            return False
    import torch

    f = lambda x: torch.as_tensor(np.broadcast_to(x, ax.shape).copy())  # noqa: E731
    hit = boxes_intersect(
        f(ego[:, None, 0]),
        f(ego[:, None, 1]),
        f(ego[:, None, 2]),
        f(length),
        f(width),
        f(ax),
        f(ay),
        f(agents[None, :, 2]),
        f(agents[None, :, 3]),
        f(agents[None, :, 4]),
    )
    return bool(hit.any())
