"""The step reward of :class:`~coworld_rl.envs.planning.PlanningEnv`, beside the scorer it mirrors.

The env tracks a plan's first 0.5 s (:mod:`~coworld_rl.rewards.tracking`, the scorer's tracker on
one candidate) and pays :func:`step_reward` of five parts (:data:`REWARD_PARTS`):

* ``nc`` — no at-fault collision (:func:`at_fault`);
* ``dac`` — every corner of the ego box on a lane (:func:`box_corners`, :func:`on_road`);
* ``ep`` — progress along the route's centreline (:class:`RouteLine`) over what the speed limit
  allows (:func:`progress_part`);
* ``ttc`` — the tracked plan clear of constant-velocity forecasts (:func:`plan_meets_forecast`,
  :func:`ttc_part`);
* ``comfort`` — the scorer's v1 comfort bounds (:func:`~coworld_rl.rewards.tracking.comfort`).

numpy on the env's per-step sizes; the box test is the scorer's own. This module reads plain
arrays (and the env's KD-tree of lane samples), never an env object.
"""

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


REWARD_PARTS = ("nc", "dac", "ep", "ttc", "comfort")
"""The parts of the step reward, in ``info["rewards"]``."""


def step_reward(parts: dict[str, float]) -> float:
    """The step reward from its parts, in PDMS's form: ``nc * dac * (5 ep + 5 ttc + 2 comfort) / 12``."""
    return parts["nc"] * parts["dac"] * (5 * parts["ep"] + 5 * parts["ttc"] + 2 * parts["comfort"]) / 12


def progress_part(s_new: float, s: float, speed_limit: float, ticks: int) -> float:
    """``ep``: route progress ``s_new - s`` (m) over what ``speed_limit`` (m/s) covers in ``ticks`` steps of DT_SIM."""
    return float(np.clip((s_new - s) / (speed_limit * ticks * DT_SIM), 0.0, 1.0))


def box_corners(poses: np.ndarray, length: float, width: float) -> np.ndarray:
    """``poses (M, 3)`` world centre poses -> ``(M, 4, 2)`` corners of the ``length x width`` box."""
    c, s = np.cos(poses[:, 2:3]), np.sin(poses[:, 2:3])
    dl = np.array([1, 1, -1, -1]) * length / 2
    dw = np.array([1, -1, -1, 1]) * width / 2
    return np.stack([poses[:, :1] + dl * c - dw * s, poses[:, 1:2] + dl * s + dw * c], -1)


def on_road(corners: np.ndarray, tree, half_width: np.ndarray, tol: float) -> np.ndarray:
    """``(M,)`` bool: every corner ``corners (M, 4, 2)`` lies on a lane (+ ``tol`` m). ``tree``: a
    ``scipy.spatial.cKDTree`` of lane samples whose half widths are ``half_width``."""
    pts = corners.reshape(-1, 2)
    dist, idx = tree.query(pts, k=1, distance_upper_bound=12.0)
    ok = np.isfinite(dist)
    ok &= dist <= half_width[np.where(ok, idx, 0)] + tol
    # the nearest sample may belong to a narrower lane than one that still holds the corner (the
    # roundabouts' 2 m wider connectors overlap the ring and sine lanes): recheck against every lane
    for i in np.nonzero(~ok)[0]:
        near = np.asarray(tree.query_ball_point(pts[i], float(half_width.max()) + tol), int)
        ok[i] = bool(len(near)) and bool((np.hypot(*(tree.data[near] - pts[i]).T) <= half_width[near] + tol).any())
    return ok.reshape(-1, 4).all(1)


def at_fault(ego_position: np.ndarray, ego_heading: float, ego_length: float, others) -> bool:
    """The at-fault rule: the collision partner is an obstacle, or a vehicle whose centre is not
    behind the ego's rear axle. ``others``: ``(position (2,), is_vehicle, collided)`` per other
    road object; partners farther than 12 m are not the ego's."""
    heading = np.array([math.cos(ego_heading), math.sin(ego_heading)])
    for position, vehicle, collided in others:
        if not collided:
            continue
        if np.linalg.norm(position - ego_position) > 12.0:
            continue
        if not vehicle or float(np.dot(position - ego_position, heading)) > -ego_length / 2:
            return True
    return False


def ttc_part(
    centre: np.ndarray,
    length: float,
    width: float,
    agents: np.ndarray,
    velocity: np.ndarray,
    valid: np.ndarray,
    horizon_s: float,
    prefilter: bool = True,
) -> float:
    """``ttc``: 0 when the tracked centre poses ``centre (S, 3)`` (t0 first) meet a valid agent
    ``agents (N, 5)`` moved at constant ``velocity (N, 2)`` within ``horizon_s``, else 1."""
    valid = valid.astype(bool)
    if not valid.any():
        return 1.0
    n = int(round(horizon_s / DT_SIM))
    hit = plan_meets_forecast(
        centre[1 : n + 1],
        float(length),
        float(width),
        agents[valid].astype(np.float64),
        velocity[valid].astype(np.float64),
        prefilter=prefilter,
    )
    return 0.0 if hit else 1.0
