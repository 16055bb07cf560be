"""The PDM centreline (EP, LK, PDM-Closed): the ego's start lane chained to its successors.

NAVSIM builds it from the lane graph: the on-route lane under the rear axle (smallest heading
error, else the closest one), then successor edges only (pdms_report §4.5). A :class:`Scene`
stores lanes as polylines in road-network order, with the centreline lanes flagged
(``lane_on_centerline``) but *not* ordered, so the order is recovered from geometry here: a lane
follows another when its first point continues the other's last point (within :data:`JOIN_GAP`,
not behind it, heading within :data:`JOIN_ANGLE`). Nothing here depends on how the lanes were cut,
so the same code serves scenes and the plain-array interface
(:func:`~coworld_rl.rewards.standalone.context_from_arrays`).

:func:`check_centerline` is the collection-wide sanity check (``coworld-rl
check-centreline --data DIR``): every flagged lane is on the chain, the chain moves
forward at every join, and the polyline never comes back to a place it has already passed.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence

import numpy as np

from coworld_rl.data import load_scenes, read_manifest

JOIN_GAP = 8.0
"""m: the largest end-to-start gap bridged between consecutive lanes. highway-env lanes meet
exactly (0 m) except where a lane ends beside its successor (the merge ramp's end: 4 m sideways)."""
JOIN_BEHIND = 0.5
"""m: a successor's first point may lie at most this far *behind* its predecessor's last point."""
JOIN_ANGLE = math.radians(60.0)
"""Largest heading change across a join."""
REVISIT_DISTANCE = 1.0
"""m: the check flags two centreline points this close whose arclengths differ by more than
:data:`REVISIT_ARCLENGTH` (the line came back to where it was)."""
REVISIT_ARCLENGTH = 10.0
FOLD_COS = -1e-3
"""The check flags consecutive segments turning by more than 90 degrees (cos < this). 90 degrees (to float32
noise) is allowed: a merge lane that ends beside its successor joins it by a square sideways step."""


def _points(lanes: np.ndarray, valid: np.ndarray, i: int) -> np.ndarray:
    p = np.asarray(lanes[i], np.float64)[np.asarray(valid[i], bool)]
    if len(p) > 1:  # drop repeated points (zero-length steps carry no direction)
        keep = np.concatenate([[True], np.hypot(*np.diff(p, axis=0).T) > 1e-9])
        p = p[keep]
    return p


def _end_heading(p: np.ndarray, end: bool) -> float:
    d = p[-1] - p[-2] if end else p[1] - p[0]
    return float(math.atan2(d[1], d[0]))


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _distance_and_heading(p: np.ndarray, q: np.ndarray) -> tuple[float, float]:
    """Distance from point ``q (2,)`` to polyline ``p (P, 2)`` and the heading of the nearest segment."""
    d = np.diff(p, axis=0)
    ln = np.hypot(d[:, 0], d[:, 1])
    u = d / ln[:, None]
    r = q[None] - p[:-1]
    s = np.clip((r * u).sum(-1), 0.0, ln)
    dist = np.hypot(*(r - s[:, None] * u).T)
    j = int(np.argmin(dist))
    return float(dist[j]), float(math.atan2(u[j, 1], u[j, 0]))


def start_lane(
    lanes: np.ndarray,
    valid: np.ndarray,
    widths: np.ndarray,
    candidates: Sequence[int],
    rear_axle: np.ndarray,
    heading: float = 0.0,
) -> int:
    """NAVSIM's starting lane among ``candidates``: a lane whose area holds the rear axle with the
    smallest heading error, else the closest lane. ``lanes (L, P, 2)``, ``valid, widths (L, P)``."""
    inside, best = [], None
    for i in candidates:
        p = _points(lanes, valid, i)
        if len(p) < 2:
            continue
        dist, h = _distance_and_heading(p, rear_axle)
        half = float(np.asarray(widths[i])[np.asarray(valid[i], bool)].max()) / 2
        if dist <= half:
            inside.append((abs(_wrap(h - heading)), dist, i))
        if best is None or dist < best[0]:
            best = (dist, i)
    if inside:
        return min(inside)[2]
    if best is None:
        raise ValueError("centreline: no lane with at least 2 points to start from")
    return best[1]


def _join(p_from: np.ndarray, p_to: np.ndarray) -> float | None:
    """Gap if ``p_to`` can follow ``p_from`` (see module doc), else None."""
    end, start = p_from[-1], p_to[0]
    gap = float(np.hypot(*(start - end)))
    if gap > JOIN_GAP:
        return None
    h = _end_heading(p_from, True)
    along = (start - end) @ np.array([math.cos(h), math.sin(h)])
    if along < -JOIN_BEHIND or abs(_wrap(_end_heading(p_to, False) - h)) > JOIN_ANGLE:
        return None
    return gap


def chain_lanes(
    lanes: np.ndarray,
    valid: np.ndarray,
    widths: np.ndarray,
    on_centerline: np.ndarray | None,
    on_route: np.ndarray | None = None,
    rear_axle=(0.0, 0.0),
    heading: float = 0.0,
) -> list[int]:
    """Lane indices of the centreline in driving order.

    Pool: the ``on_centerline`` lanes; if none are flagged, the ``on_route`` lanes; else every lane.
    From the start lane (:func:`start_lane`, at ``rear_axle`` with ``heading``) follow successors
    (the continuing lane with the smallest gap), and prepend predecessors the same way, so a start
    lane picked just past a lane joint keeps the flagged lane it came from. A lane is used once.
    """
    n = len(lanes)
    pool = [i for i in range(n) if on_centerline is not None and bool(on_centerline[i])]
    if not pool and on_route is not None:
        pool = [i for i in range(n) if bool(on_route[i])]
    if not pool:
        pool = list(range(n))
    pts = {i: _points(lanes, valid, i) for i in pool}
    pool = [i for i in pool if len(pts[i]) >= 2]
    if not pool:
        raise ValueError("centreline: no lane with at least 2 points")
    first = start_lane(lanes, valid, widths, pool, np.asarray(rear_axle, np.float64), heading)
    chain, used = [first], {first}
    while True:  # successors
        nxt = [(g, j) for j in pool if j not in used and (g := _join(pts[chain[-1]], pts[j])) is not None]
        if not nxt:
            break
        chain.append(min(nxt)[1])
        used.add(chain[-1])
    while True:  # predecessors (only flagged lanes: an unflagged pool has no notion of "behind the start")
        if on_centerline is None or not np.any(on_centerline):
            break
        prv = [(g, j) for j in pool if j not in used and (g := _join(pts[j], pts[chain[0]])) is not None]
        if not prv:
            break
        chain.insert(0, min(prv)[1])
        used.add(chain[0])
    return chain


def centerline_points(lanes: np.ndarray, valid: np.ndarray, chain: Sequence[int]) -> np.ndarray:
    """``(P, 2)`` float64 polyline through the chained lanes (a joint point shared by two lanes once)."""
    parts = []
    for i in chain:
        p = _points(lanes, valid, i)
        if parts and np.hypot(*(p[0] - parts[-1][-1])) <= 1e-6:
            p = p[1:]
        parts.append(p)
    pts = np.concatenate(parts)
    if len(pts) < 2:
        raise ValueError("centreline has fewer than 2 points")
    return pts


def scene_chain(scene) -> list[int]:
    """:func:`chain_lanes` for a :class:`~coworld_rl.types.Scene` (rear axle at ``(-length/2, 0)``)."""
    return chain_lanes(
        scene.lanes,
        scene.lanes_valid,
        scene.lane_widths,
        scene.lane_on_centerline,
        scene.lane_on_route,
        rear_axle=(-float(scene.ego_size[0]) / 2, 0.0),
        heading=0.0,
    )


def check_polyline(pts: np.ndarray) -> list[str]:
    """Problems of a centreline polyline ``(P, 2)``: fold-backs (a turn past 90 degrees between
    consecutive segments) and self-revisits (two points within :data:`REVISIT_DISTANCE` m that are
    more than :data:`REVISIT_ARCLENGTH` m apart along the line). Empty when it is sound."""
    problems = []
    d = np.diff(pts, axis=0)
    ln = np.hypot(d[:, 0], d[:, 1])
    u = d / np.maximum(ln, 1e-12)[:, None]
    cos = (u[1:] * u[:-1]).sum(-1)
    folds = np.nonzero(cos < FOLD_COS)[0]
    if len(folds):
        problems.append(
            f"folds back at {len(folds)} joint(s), first at point {folds[0] + 1} {pts[folds[0] + 1].round(2).tolist()}"
        )
    cum = np.concatenate([[0.0], np.cumsum(ln)])
    # densify to <= 0.5 m spacing so the revisit test cannot step over a crossing
    dense, arc = [pts[:1]], [cum[:1]]
    for k in range(len(d)):
        m = max(1, int(math.ceil(ln[k] / 0.5)))
        f = np.arange(1, m + 1) / m
        dense.append(pts[k] + f[:, None] * d[k])
        arc.append(cum[k] + f * ln[k])
    q, s = np.concatenate(dense), np.concatenate(arc)
    far = np.abs(s[:, None] - s[None]) > REVISIT_ARCLENGTH
    close = np.hypot(q[:, None, 0] - q[None, :, 0], q[:, None, 1] - q[None, :, 1]) < REVISIT_DISTANCE
    hit = np.argwhere(far & close)
    if len(hit):
        i, j = hit[0]
        problems.append(
            f"revisits itself: arclength {s[i]:.1f} m and {s[j]:.1f} m are {np.hypot(*(q[i] - q[j])):.2f} m apart"
        )
    return problems


def check_centerline(scene, chain: Sequence[int] | None = None) -> list[str]:
    """Problems of a scene's centreline (empty when it passes): flagged lanes the chain does not
    reach, a join that steps backwards or turns sharply, fold-backs and self-revisits of the polyline
    (:func:`check_polyline`). ``chain`` defaults to :func:`scene_chain` (pass another order to test it)."""
    chain = list(scene_chain(scene) if chain is None else chain)
    problems = []
    flagged = set(np.nonzero(scene.lane_on_centerline)[0].tolist())
    missing = sorted(flagged - set(chain))
    if missing:
        problems.append(f"flagged lanes {missing} are not on the chain {chain}")
    for a, b in zip(chain[:-1], chain[1:]):
        pa, pb = _points(scene.lanes, scene.lanes_valid, a), _points(scene.lanes, scene.lanes_valid, b)
        if _join(pa, pb) is None:
            problems.append(f"lane {b} does not continue lane {a} (gap {np.hypot(*(pb[0] - pa[-1])):.1f} m)")
    problems += check_polyline(centerline_points(scene.lanes, scene.lanes_valid, chain))
    return problems


def check_collection(data_dir, splits: Sequence[str] = ("train", "val", "test"), subset: str = "all") -> dict:
    """Run :func:`check_centerline` on every scene of a collection. Returns ``{"scenes": n,
    "failures": {scene_id: [problems]}, "reordered": k}`` where ``reordered`` counts scenes whose
    chain differs from the flagged lanes' storage order."""
    present = {sh.get("split") for sh in read_manifest(data_dir)["shards"]}
    n, failures, reordered = 0, {}, 0
    for split in splits:
        if split not in present:
            continue
        for s in load_scenes(data_dir, split, subset=subset):
            n += 1
            chain = scene_chain(s)
            if chain != np.nonzero(s.lane_on_centerline)[0].tolist():
                reordered += 1
            problems = check_centerline(s, chain)
            if problems:
                failures[s.scene_id] = problems
    return {"scenes": n, "failures": failures, "reordered": reordered}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="coworld-rl check-centreline", description="Check the centreline of every scene of a collection."
    )
    p.add_argument("--data", required=True, help="data directory (manifest.json + shards)")
    p.add_argument("--splits", nargs="+", default=["train", "val", "test"])
    args = p.parse_args(argv)
    res = check_collection(args.data, args.splits)
    for sid, probs in res["failures"].items():
        print(f"FAIL {sid}: " + "; ".join(probs))
    print(
        f"{res['scenes']} scenes, {len(res['failures'])} failures, {res['reordered']} chained in a different "
        "order than stored"
    )
    return 1 if res["failures"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
