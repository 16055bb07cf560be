"""NAVSIM v1.1 PDMS and v2 EPDMS, batched over scenes x candidates in torch (pdms_report.md §1, §4).

``score(scenes_or_context, trajectories (B, G, T, 3)) -> PDMSResult`` of ``(B, G)`` tensors.

Pipeline per candidate (all candidates at once): centre-pose plan -> rear-axle reference at 10 Hz
-> LQR + kinematic bicycle (:mod:`coworld_rl.rewards.simulate`) -> 41 states -> sub-metrics
against the logged (non-reactive) agents and the lane map -> aggregation. Contacts (NC, TTC) live in
:mod:`~coworld_rl.rewards.collisions`, the comfort checks in :mod:`~coworld_rl.rewards.comfort`.

Sub-metrics (NAVSIM names; ``B, G`` shaped):

* ``nc``  no at-fault collision, first-contact rule per (candidate, agent): STOPPED_EGO and
  ACTIVE_REAR are not at fault, STOPPED_TRACK and ACTIVE_FRONT are, ACTIVE_LATERAL only while the
  ego straddles lanes or is off road. A Scene carries no object type, so every agent counts as
  a vehicle and an at-fault contact gives 0: NAVSIM's 0.5 for static objects (cones, barriers)
  never occurs. highway-env's stopped ``Obstacle`` (highway/obstacle) is a zero-speed agent, i.e.
  a STOPPED_TRACK contact, scored 0 like a stopped car.
* ``dac`` drivable area: 0 if any ego corner at any state is outside every lane (see
  :mod:`coworld_rl.rewards.geometry` for the boundary tolerance).
* ``ddc`` driving direction (v2 rule, with the junction exemption): 1 / 0.5 / 0 from the distance
  driven outside the route's lanes within any 1 s window (< 2 m / < 6 m / more).
* ``ttc`` v1 time-to-collision (t = 0..40, agent frames up to 4.9 s: past 4 s the log is extended
  by constant velocity). ``ttc_v2`` is v2's (t = 0..31) and enters EPDMS.
* ``ep`` ego progress (v1 value) against ``scene.reference_progress``, pairwise, 5 m threshold;
  ``ep_v2`` is v2's unmasked, clipped variant. ``progress`` is the raw centreline progress (m).
* ``comfort`` v1 comfort (six Savitzky-Golay checks on the 41 states).
* ``lk`` lane keeping, ``hc`` history comfort, ``ec`` extended (two-frame) comfort (v2).
  ``ec`` compares with the previous frame's simulated states; pass ``previous_states`` (e.g. the
  ``states`` of the previous frame's result); without them ``ec`` is 1 (and keeps its weight 2).
* ``tlc`` traffic-light compliance: highway-env has **no traffic lights**, so it is 1 everywhere.
* ``pdms = nc * dac * (5 ep + 5 ttc + 2 comfort) / 12``.
* ``epdms = nc' dac' ddc' tlc' * (5 ep_v2 + 5 ttc_v2' + 2 lk' + 2 hc + 2 ec) / 16`` with NAVSIM
  v2.2's human penalty filter (m' = 1 where the logged expert scores m = 0); ``epdms_star`` is the
  same without the filter (the paper's pre-fix EPDMS*).

EP reference. ``reference_progress`` is the PDM-Closed-style planner's raw progress times its
multiplier (NC * DAC), computed once per scene by :func:`coworld_rl.rewards.metric_cache`; the
candidate's EP is ``p m / max(ref, p m)`` when that max exceeds 5 m. ``ep_mode="group"``
normalises over the candidates of each scene instead (PDM-Closed's own internal scoring).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import torch

from coworld_rl.rewards.collisions import (  # noqa: F401  (re-exported: scorer.X stays valid)
    CONTACT_WINDOW,
    COS_AHEAD,
    COS_BEHIND,
    STOPPED_EGO_SPEED,
    TTC_OFFSETS,
    TTC_STOPPED_SPEED,
    TTC_V2_LAST_STEP,
    WINDOW_MARGIN,
    _contacts,
    _windowed_contacts,
    candidate_agent_pairs,
    collision_metrics,
)
from coworld_rl.rewards.comfort import (  # noqa: F401
    DT,
    EC_LIMITS,
    JERK,
    LAT_ACC,
    LON_ACC,
    LON_JERK,
    YAW_ACC,
    YAW_RATE,
    comfort_v1,
    comfort_v2,
    extended_comfort,
    history_comfort,
    hypot_head,
    phase_unwrap,
)
from coworld_rl.rewards.comfort_rows import comfort_v1_rows, history_comfort_rows
from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.geometry import box_corners, lane_bits, lane_membership
from coworld_rl.rewards.heap import keep_freed_heap
from coworld_rl.rewards.pool import parallel_raw
from coworld_rl.rewards.simulate import STATE_KEYS, reference_poses, reference_rows, simulate_reference, simulate_rows
from coworld_rl.rewards.subcells import SUB, fine_table, lane_bits_fast, lane_bits_fine, subcell_table
from coworld_rl.types import T_PLAN, Scene

# --- NAVSIM scorer constants (PDMScorerConfig, v1 L35-58 / v2 L40-73) -------------------------
PROGRESS_WEIGHT, TTC_WEIGHT, COMFORT_WEIGHT = 5.0, 5.0, 2.0
LANE_KEEPING_WEIGHT, HISTORY_COMFORT_WEIGHT, EXTENDED_COMFORT_WEIGHT = 2.0, 2.0, 2.0
PROGRESS_DISTANCE_THRESHOLD = 5.0
DDC_HORIZON = 10
DDC_COMPLIANCE, DDC_VIOLATION = 2.0, 6.0
LK_STEPS = 20
CANDIDATE_CHUNK = 1024
"""Candidates simulated and checked at once (bounds memory; results do not depend on it)."""
FAST = {
    "chunk": 4096,
    "sim_dtype": torch.float64,
    "threads": 1,
    "workers": 1,
    "min_parallel": 1024,
    "keep_heap": 256 << 20,
}
"""``score(..., fast=True)``: larger candidate chunks (fewer, longer tensor ops; on the 2-core CPU
1k-16k chunks timed the same) and the tracker / bicycle precision. ``sim_dtype`` is float64 or
float32 (anything else is refused). In float32 the curvature fit is still solved in float64: its
system is singular in float32 for a plan that stands still, which made every stopped plan NaN (PDMS
0) before; ``tests/test_faults.py`` scores a stopped plan in both dtypes, fast and not. float32 was
not measurably faster on the 2-core CPU, so it stays float64; ``score(..., sim_dtype=torch.float32)``
tries it (e.g. on a GPU; ``bench/scorer.py --check-float32 4`` compares the pass/fail sub-metrics).

``threads``: torch intra-op threads while a fast call runs (the caller's setting is restored
after; None keeps it). Most of the scorer's ops are on tensors of 10^3-10^5 elements, where a
second OpenMP thread adds more synchronisation than work: on the shared 2-core machine (load ~3
from other jobs) the fast path at G = 256 ran 8.5k candidates/s on 1 thread and 0.6k on 2, whose
spinning workers also burn the CPU time (``bench/scorer.py --threads 2 1``). To use more cores,
score independent batches in separate processes, or set ``workers``.

``keep_heap``: bytes of freed heap the process keeps for reuse (glibc's trim threshold, set on
the first fast call; :func:`~coworld_rl.rewards.heap.keep_freed_heap`). Without it glibc returns
the heap top after every chunk and the next chunk faults it back in: at G = 4096 that was ~16 % of
the CPU time. Process-wide and one-way; 0 or None leaves malloc alone.

``workers``: processes that share one fast call's candidates (:mod:`~coworld_rl.rewards.pool`:
the caller plus ``workers - 1`` persistent spawned processes, same sub-metrics); 1 scores in the
caller only. Calls with fewer than ``min_parallel`` candidates (B x G) or G < ``workers`` stay
in the caller; ``bench/scorer.py --workers 2`` measures it (a gain needs an idle second core).

The fast path also looks lane sets up through a per-context raster of 1/8 m sub-cells
(:func:`~coworld_rl.rewards.subcells.fine_table`: one gather per point, the exact lane test only
where a lane edge crosses the sub-cell; built on the first fast call, ~0.1 s a scene, so not for
one-off scoring such as the metric cache) and builds the six area points per state directly,
pre-scaled and point-major (:func:`_area_points`); both give the same values as the default path.
It runs v1 comfort and HC on the simulation's time-major rows (:mod:`~coworld_rl.rewards.comfort_rows`)
and asks the simulation for the candidate-major geometry keys only (:data:`GEOMETRY_KEYS`).

The reference path, ``score(..., reference=True)``, runs NAVSIM's step-by-step tracker loop
(:func:`~coworld_rl.rewards.simulate.simulate_reference`) and tests every state of every broad-phase
candidate/agent pair (:func:`_contacts`); the default path runs the fused tracker loop and the
windowed contact test. They agree on every sub-metric (``bench/scorer.py --check-reference 16``
compares them on the test scenes); ``tests/test_scorer_speed_equiv.py`` checks it in CI."""

METRIC_KEYS = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "pdms", "lk", "hc", "ec", "epdms")
"""The sub-metrics and aggregates every consumer reads (summary.json, rewards)."""
METRIC_LABELS = {
    "nc": "NC",
    "dac": "DAC",
    "ddc": "DDC",
    "ttc": "TTC",
    "comfort": "C",
    "ep": "EP",
    "pdms": "PDMS",
    "lk": "LK",
    "hc": "HC",
    "ec": "EC",
    "epdms": "EPDMS",
}
"""Their column headers in the tables and plots."""


@dataclass
class PDMSResult(Mapping):
    """Per-candidate scores, each ``(B, G)`` float64. Dict access: ``result["pdms"]``; iteration
    runs over :data:`METRIC_KEYS` plus the extras (``progress, ttc_v2, ep_v2, tlc, epdms_star``).
    ``states`` (not a key) holds the simulated rear-axle states, a dict of ``(B, G, S)`` tensors
    (see :data:`~coworld_rl.rewards.simulate.STATE_KEYS`), to pass as the next frame's
    ``previous_states``."""

    nc: torch.Tensor
    dac: torch.Tensor
    ddc: torch.Tensor
    ttc: torch.Tensor
    ep: torch.Tensor
    comfort: torch.Tensor
    pdms: torch.Tensor
    lk: torch.Tensor
    hc: torch.Tensor
    ec: torch.Tensor
    epdms: torch.Tensor
    progress: torch.Tensor
    ttc_v2: torch.Tensor
    ep_v2: torch.Tensor
    tlc: torch.Tensor
    epdms_star: torch.Tensor
    states: dict[str, torch.Tensor] | None = field(default=None, repr=False)

    def _keys(self) -> list[str]:
        return [f.name for f in fields(self) if f.name != "states"]

    def __getitem__(self, key: str) -> torch.Tensor:
        if key not in self._keys():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self):
        return iter(self._keys())

    def __len__(self) -> int:
        return len(self._keys())


# ============================================================================== simulation
def _as_trajectories(trajectories, batch: int) -> torch.Tensor:
    """Validate ``(B, G, T, 3)`` plans and return them as float64."""
    t = torch.as_tensor(trajectories)
    if t.dim() != 4 or t.shape[-1] != 3:
        raise ValueError(f"score: trajectories must have shape (B, G, T, 3), got {tuple(t.shape)}")
    if t.shape[0] != batch:
        raise ValueError(f"score: trajectories have B={t.shape[0]} but {batch} scenes were given")
    if t.shape[2] != T_PLAN:
        raise ValueError(f"score: trajectories have horizon T={t.shape[2]}, expected {T_PLAN} poses at 2 Hz (4 s)")
    if t.shape[1] < 1:
        raise ValueError("score: trajectories have G=0 candidates")
    t = t.detach().to(torch.float64)
    if not torch.isfinite(t).all():
        bad = (~torch.isfinite(t)).nonzero()[0].tolist()
        raise ValueError(f"score: trajectories hold NaN/inf (first at index {bad})")
    return t


SCORED_KEYS = ("x", "y", "heading", "vx", "vy", "ax", "ay", "yaw_rate", "yaw_acc")
"""The state keys the sub-metrics read (:func:`raw_metrics` asks the fused simulation for these only
unless the states are returned)."""
GEOMETRY_KEYS = ("x", "y", "heading", "vx", "vy")
"""The keys the fast path needs candidate-major (its comfort checks read the time-major rows)."""


def simulate_candidates(
    ctx: ScoringContext,
    traj: torch.Tensor,
    dtype: torch.dtype = torch.float64,
    reference: bool = False,
    keys: tuple[str, ...] | None = None,
    rows_out: dict | None = None,
) -> dict[str, torch.Tensor]:
    """``traj (B, G, T, 3)`` centre poses -> simulated rear-axle states, dict of ``(B, G, S)``
    float64. ``dtype`` is the precision the tracker and bicycle run in (see :data:`FAST`);
    ``reference``: NAVSIM's step-by-step form (:func:`~coworld_rl.rewards.simulate.simulate_reference`);
    ``keys``: the fused simulation returns only these (default all); ``rows_out``: receives its
    time-major ``(S, B G)`` rows (:func:`~coworld_rl.rewards.simulate.simulate_rows`)."""
    b, g = traj.shape[:2]
    traj = traj.to(dtype)
    rep = lambda x: x[:, None].expand(b, g).reshape(-1).to(dtype)  # noqa: E731
    offset = rep(ctx.length / 2)
    zero = torch.zeros_like(offset)
    init = {key: zero for key in STATE_KEYS}
    init.update(
        x=-offset,
        vx=rep(ctx.v0),
        ax=rep(ctx.ax0),
        ay=rep(ctx.ay0),
        steering=rep(ctx.steering0),
        yaw_rate=rep(ctx.yaw_rate0),
    )
    plan = traj.reshape(b * g, T_PLAN, 3)
    if reference:
        states = simulate_reference(reference_poses(plan, offset), init, rep(ctx.length))
    else:  # the fused simulation runs time-major from the reference poses on
        states = simulate_rows(reference_rows(plan, offset), init, rep(ctx.length), keys, rows_out)
    return {k: v.reshape(b, g, -1).to(torch.float64) for k, v in states.items()}


# ============================================================================== map queries
def _lane_hits(grid: dict, px: torch.Tensor, py: torch.Tensor, n_lanes: int) -> torch.Tensor:
    """``px, py (B, Q)`` -> ``(B, Q, n_lanes)`` bool: which lanes' areas contain each point."""
    return lane_membership(grid, px, py)[..., :n_lanes]


def ego_geometry(ctx: ScoringContext, st: dict[str, torch.Tensor], corners: bool = True) -> dict[str, torch.Tensor]:
    """Centre, rear axle, speed and box of every state: ``(B, G, S)`` tensors, corners ``(B, G, S, 4, 2)``
    (left out when ``corners`` is False: the fast path builds its area points itself, :func:`_area_points`)."""
    d = (ctx.length / 2)[:, None, None]
    c, s = torch.cos(st["heading"]), torch.sin(st["heading"])
    cx, cy = st["x"] + d * c, st["y"] + d * s
    geo = {
        "cx": cx,
        "cy": cy,
        "rx": st["x"],
        "ry": st["y"],
        "h": st["heading"],
        "cos": c,
        "sin": s,
        "speed": hypot_head(st["vx"], st["vy"], 1),
    }
    if corners:
        geo["corners"] = box_corners(cx, cy, st["heading"], ctx.length[:, None, None], ctx.width[:, None, None])
    return geo


def _area_points(
    ctx: ScoringContext, geo: dict[str, torch.Tensor], scale: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor]:
    """The six points :func:`area_flags` looks up per state (corners FL, RL, RR, FR, centre, rear
    axle) times ``scale`` (a power of two: exact), ``px, py (B, 6 G S)`` in point-major layout
    (point k of every state is the contiguous block ``[:, k G S:(k + 1) G S]``): the corners in
    :func:`~coworld_rl.rewards.geometry.box_corners`' arithmetic (same values, scaled), without
    the corner stack and copies."""
    b, g, s = geo["cx"].shape
    half_l, half_w = (ctx.length * (scale / 2))[:, None], (ctx.width * (scale / 2))[:, None]
    dl = torch.cat([half_l, -half_l, -half_l, half_l], 1)[:, :, None, None]  # (B, 4, 1, 1)
    dw = torch.cat([half_w, half_w, -half_w, -half_w], 1)[:, :, None, None]
    c, sn = geo["cos"][:, None], geo["sin"][:, None]  # (B, 1, G, S)
    out = []
    for centre, rear, u, v, sign in (("cx", "rx", c, sn, -1.0), ("cy", "ry", sn, c, 1.0)):
        pts = torch.empty(b, 6, g, s, dtype=c.dtype, device=c.device)
        torch.mul(dl, u, out=pts[:, :4]).add_(geo[centre][:, None] * scale)  # x + dl c (a + b == b + a exactly)
        pts[:, :4].add_(dw * v, alpha=sign)  # - dw s (x) / + dw c (y), as box_corners
        torch.mul(geo[centre], scale, out=pts[:, 4])
        torch.mul(geo[rear], scale, out=pts[:, 5])
        out.append(pts.reshape(b, -1))
    return out[0], out[1]


def _grid_bits(
    ctx: ScoringContext, name: str, px: torch.Tensor, py: torch.Tensor, fast: bool, scaled: bool = False
) -> torch.Tensor:
    """Lane bitmasks ``(B, Q)`` of points ``(B, Q)`` on the context's grid ``name`` (``"lanes"`` or
    ``"centerline_grid"``); ``fast``: through the flat fine table (or, where it does not apply,
    the two-level sub-cell table; same values, built once per context: worth it only when many
    candidates are scored, hence the fast path only). ``scaled``: the points are given times
    :data:`~coworld_rl.rewards.subcells.SUB` (exact), as the fine lookup takes them."""
    grid = getattr(ctx, name)
    if not fast:
        return lane_bits(grid, px / SUB if scaled else px, py / SUB if scaled else py)
    key = ("subcells", name)
    if key not in ctx.extras:
        sub = subcell_table(grid)
        ctx.extras[key] = (sub, fine_table(grid, sub))
    sub, fine = ctx.extras[key]
    if fine is not None:
        return lane_bits_fine(grid, fine, px if scaled else px * SUB, py if scaled else py * SUB)
    return lane_bits_fast(grid, sub, px / SUB if scaled else px, py / SUB if scaled else py)


def area_flags(ctx: ScoringContext, geo: dict[str, torch.Tensor], fast: bool = False) -> dict[str, torch.Tensor]:
    """NAVSIM ``_calculate_ego_area`` per state (pdms_report §4.0), ``(B, G, S)`` bool each:
    ``non_drivable``, ``multiple_lanes``, ``oncoming`` (centre in no route lane), ``centre_junction``,
    ``rear_junction``. ``fast``: lane sets through the fine sub-cell table (:mod:`~coworld_rl.rewards.subcells`),
    with the points built point-major and pre-scaled (:func:`_area_points`)."""
    b, g, s = geo["cx"].shape
    n_lanes = ctx.lane_on_route.shape[1]
    use_bits = "inside_bits" in ctx.lanes
    state_major = "corners" in geo
    if state_major:
        pts = torch.cat(
            [
                geo["corners"],
                torch.stack([geo["cx"], geo["cy"]], -1)[..., None, :],
                torch.stack([geo["rx"], geo["ry"]], -1)[..., None, :],
            ],
            -2,
        )  # (B, G, S, 6, 2)
        px, py = pts[..., 0].reshape(b, -1), pts[..., 1].reshape(b, -1)
    else:  # point-major, pre-scaled for the fine lookup
        px, py = _area_points(ctx, geo, SUB if use_bits else 1.0)

    def per_point(x: torch.Tensor) -> torch.Tensor:  # (B, Q, ...) -> (B, G, S, 6, ...)
        if state_major:
            return x.reshape(b, g, s, 6, *x.shape[2:])
        return x.reshape(b, 6, g, s, *x.shape[2:]).movedim(1, 3)

    if use_bits:  # lane sets as bitmasks: set algebra with integer ops
        m = per_point(_grid_bits(ctx, "lanes", px, py, fast, scaled=not state_major))
        shifts = torch.arange(n_lanes, device=m.device)
        route = (ctx.lane_on_route.long() << shifts).sum(-1)[:, None, None]
        junction = (ctx.lane_in_junction.long() << shifts).sum(-1)[:, None, None]
        c0, c1, c2, c3, centre, rear = m.unbind(-1)
        any_c, all_c = c0 | c1 | c2 | c3, c0 & c1 & c2 & c3
        return {
            # a corner in no lane: the least of the four sets is empty (lane bitmasks are >= 0)
            "non_drivable": torch.minimum(torch.minimum(c0, c1), torch.minimum(c2, c3)) == 0,
            "multiple_lanes": ((any_c & (any_c - 1)) != 0) & (all_c == 0),
            "oncoming": (centre & route) == 0,
            "centre_junction": (centre & junction) != 0,
            "rear_junction": (rear & junction) != 0,
        }
    hits = per_point(_lane_hits(ctx.lanes, px, py, n_lanes))  # (B, G, S, 6, L)
    corners = hits[..., :4, :]
    in_any = corners.any(-1)  # (B, G, S, 4)
    any_corner = corners.any(-2)  # (B, G, S, L)
    all_corner = corners.all(-2)
    route = ctx.lane_on_route[:, None, None, :]
    junction = ctx.lane_in_junction[:, None, None, :]
    return {
        "non_drivable": ~in_any.all(-1),
        "multiple_lanes": (any_corner.sum(-1) > 1) & ~all_corner.any(-1),
        "oncoming": ~(hits[..., 4, :] & route).any(-1),
        "centre_junction": (hits[..., 4, :] & junction).any(-1),
        "rear_junction": (hits[..., 5, :] & junction).any(-1),
    }


# ============================================================================== map metrics
def progress_along(ctx: ScoringContext, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """shapely ``LineString.project`` of points ``(B, Q)`` onto each scene's centreline -> ``(B, Q)``."""
    cl = ctx.centerline
    sx, sy = cl["start"][:, None, :, 0], cl["start"][:, None, :, 1]
    ux, uy = cl["direction"][:, None, :, 0], cl["direction"][:, None, :, 1]
    ln = cl["length"][:, None]
    rx, ry = px[..., None] - sx, py[..., None] - sy
    sc = torch.minimum((rx * ux + ry * uy).clamp_min(0.0), ln)
    d2 = (rx - sc * ux) ** 2 + (ry - sc * uy) ** 2
    d2 = torch.where(cl["radius0"][:, None] > 0, d2, torch.full_like(d2, float("inf")))
    j = d2.argmin(-1, keepdim=True)
    return (cl["cumlen"][:, None].expand_as(d2).gather(-1, j) + sc.gather(-1, j))[..., 0]


def progress_along_fast(ctx: ScoringContext, px: torch.Tensor, py: torch.Tensor) -> torch.Tensor:
    """:func:`progress_along` in fused in-place ops on the ``(B, Q, K)`` point/segment table (8
    passes instead of 15; equal up to rounding, and where two segments tie for the nearest, at a
    shared vertex, both give the same progress to rounding)."""
    cl = ctx.centerline
    sx, sy = cl["start"][:, None, :, 0], cl["start"][:, None, :, 1]
    ux, uy = cl["direction"][:, None, :, 0], cl["direction"][:, None, :, 1]
    rx, ry = px[..., None] - sx, py[..., None] - sy
    sc = torch.mul(rx, ux).addcmul_(ry, uy).clamp_min_(0.0)
    sc = torch.minimum(sc, cl["length"][:, None], out=sc)
    d2 = rx.addcmul_(sc, ux, value=-1.0).square_()
    d2.addcmul_(ry.addcmul_(sc, uy, value=-1.0), ry).masked_fill_(~(cl["radius0"] > 0)[:, None], float("inf"))
    j = d2.argmin(-1, keepdim=True)
    return (cl["cumlen"][:, None].expand_as(d2).gather(-1, j) + sc.gather(-1, j))[..., 0]


def driving_direction(geo: dict[str, torch.Tensor], flags: dict[str, torch.Tensor]) -> torch.Tensor:
    """DDC (v2, §4.3): ``(B, G)`` in {0, 0.5, 1}. Only the candidates with a state in no route
    lane (outside a junction) drive any counted distance, so the steps are computed for those rows
    only (the others' worst window is 0; same values: hypot on contiguous rows either way)."""
    counted = flags["oncoming"] & ~flags["centre_junction"]
    b, g, s = counted.shape
    worst = torch.zeros(b * g, dtype=geo["cx"].dtype, device=counted.device)
    rows = torch.nonzero(counted.reshape(b * g, s).any(-1), as_tuple=True)[0]
    if rows.numel():
        cx, cy = (geo[k].reshape(b * g, s).index_select(0, rows) for k in ("cx", "cy"))
        step = torch.hypot(torch.diff(cx, dim=-1), torch.diff(cy, dim=-1))
        step = torch.cat([torch.zeros_like(step[..., :1]), step], -1)
        step = step * counted.reshape(b * g, s).index_select(0, rows)
        csum = torch.cumsum(step, -1)
        lagged = torch.cat([torch.zeros_like(csum[..., : DDC_HORIZON + 1]), csum[..., : -(DDC_HORIZON + 1)]], -1)
        worst.index_copy_(0, rows, (csum - lagged).amax(-1))
    worst = worst.reshape(b, g)
    return torch.where(worst < DDC_COMPLIANCE, 1.0, torch.where(worst < DDC_VIOLATION, 0.5, 0.0)).to(torch.float64)


def lane_keeping(
    ctx: ScoringContext, geo: dict[str, torch.Tensor], flags: dict[str, torch.Tensor], fast: bool = False
) -> torch.Tensor:
    """LK (v2, §4.10): 0 if the centre is > 0.5 m off the centreline for 20 consecutive
    non-junction states (junction states neither count nor reset). ``fast``: see :func:`area_flags`."""
    b, g, s = geo["cx"].shape
    px, py = geo["cx"].reshape(b, -1), geo["cy"].reshape(b, -1)
    if fast and "inside_bits" in ctx.centerline_grid:
        off = (_grid_bits(ctx, "centerline_grid", px, py, True) == 0).reshape(b, g, s)
    else:
        off = ~_lane_hits(ctx.centerline_grid, px, py, 1)[..., 0].reshape(b, g, s)
    skip = flags["centre_junction"]
    count = torch.cumsum((off & ~skip).to(torch.int64), -1)
    reset = ~off & ~skip
    t = torch.arange(s, device=off.device).expand_as(count)
    last_reset = torch.cummax(torch.where(reset, t, torch.full_like(t, -1)), -1).values
    base = torch.where(last_reset >= 0, count.gather(-1, last_reset.clamp_min(0)), torch.zeros_like(count))
    return torch.where((count - base).amax(-1) >= LK_STEPS, 0.0, 1.0).to(torch.float64)


# ============================================================================== per-candidate metrics
def raw_metrics(
    ctx: ScoringContext,
    traj: torch.Tensor,
    previous_states: dict | None = None,
    keep_states: bool = False,
    sim_dtype: torch.dtype = torch.float64,
    reference: bool = False,
    fast: bool = False,
) -> dict[str, torch.Tensor]:
    """Every sub-metric before aggregation, ``(B, G)`` each, for validated plans ``(B, G, T, 3)``.
    ``reference``: the step-by-step simulation and the full contact test (see :func:`score`);
    ``fast``: the :data:`FAST` lookups (same values)."""
    fast = fast and not reference
    rows: dict | None = {} if fast else None  # fast: comfort and HC on the time-major rows (comfort_rows)
    keys = (
        None if keep_states else (GEOMETRY_KEYS + ("ax", "ay") * (previous_states is not None) if fast else SCORED_KEYS)
    )
    st = simulate_candidates(ctx, traj, sim_dtype, reference, keys, rows)
    geo = ego_geometry(ctx, st, corners=not fast)
    flags = area_flags(ctx, geo, fast)
    out = collision_metrics(ctx, geo, flags, reference)
    out["dac"] = (~flags["non_drivable"].any(-1)).to(torch.float64)
    out["ddc"] = driving_direction(geo, flags)
    b, g, s = geo["cx"].shape
    # state 0 is the same for every candidate of a scene: project it once per scene
    project = progress_along_fast if fast else progress_along
    start = project(ctx, geo["cx"][:, :1, 0], geo["cy"][:, :1, 0])  # (B, 1)
    end = project(ctx, geo["cx"][..., -1], geo["cy"][..., -1])  # (B, G)
    out["progress"] = (end - start).clamp_min(0.0)
    out["comfort"] = comfort_v1_rows(rows, b) if fast else comfort_v1(st["ax"], st["ay"], st["heading"])
    out["lk"] = lane_keeping(ctx, geo, flags, fast)
    out["hc"] = history_comfort_rows(ctx, rows, b) if fast else history_comfort(ctx, st)
    out["ec"] = extended_comfort(st, previous_states)
    if keep_states:
        out["states"] = st
    return out


def _chunked_raw(
    ctx: ScoringContext,
    traj: torch.Tensor,
    previous_states,
    keep_states: bool,
    fast: bool = False,
    sim_dtype: torch.dtype | None = None,
    reference: bool = False,
) -> dict[str, Any]:
    b, g = traj.shape[:2]
    step = max(1, (FAST["chunk"] if fast else CANDIDATE_CHUNK) // b)
    sim_dtype = sim_dtype or (FAST["sim_dtype"] if fast else torch.float64)
    parts = []
    for j in range(0, g, step):
        prev = None
        if previous_states is not None:
            prev = {
                k: (v if v.shape[1] == 1 else v[:, j : j + step])
                for k, v in previous_states.items()
                if torch.is_tensor(v)
            }
        parts.append(raw_metrics(ctx, traj[:, j : j + step], prev, keep_states, sim_dtype, reference, fast))
    out: dict[str, Any] = {}
    for k in parts[0]:
        if k == "states":
            out[k] = {s: torch.cat([p[k][s] for p in parts], 1) for s in parts[0][k]}
        else:
            out[k] = torch.cat([p[k] for p in parts], 1)
    return out


def _human_metrics(ctx: ScoringContext) -> dict[str, torch.Tensor]:
    """The logged expert's sub-metrics (B, 1), scored alone without history (NAVSIM v2 human
    filter); cached on the context."""
    if "human" not in ctx.extras:
        ctx.extras["human"] = raw_metrics(ctx, ctx.future[:, None])
    return ctx.extras["human"]


def aggregate(
    raw: dict[str, torch.Tensor],
    reference: torch.Tensor | None,
    human: dict[str, torch.Tensor] | None,
    ep_mode: str = "reference",
) -> dict[str, torch.Tensor]:
    """PDMS (v1) and EPDMS (v2) from raw sub-metrics ``(B, G)``; ``reference (B,)`` progress."""
    p = raw["progress"]
    mult1 = raw["nc"] * raw["dac"]
    mult2 = mult1 * raw["ddc"]
    if ep_mode == "reference":
        ref = reference[:, None]
        m1 = torch.maximum(ref, p * mult1)
        m2 = torch.maximum(ref, p * mult2)
    elif ep_mode == "group":
        m1 = (p * mult1).amax(1, keepdim=True).expand_as(p)
        m2 = (p * mult2).amax(1, keepdim=True).expand_as(p)
    else:
        raise ValueError(f"ep_mode must be 'reference' or 'group', got {ep_mode!r}")
    ep = torch.where(m1 > PROGRESS_DISTANCE_THRESHOLD, p * mult1 / m1.clamp_min(1e-12), (mult1 > 0).to(p.dtype))
    ep2 = torch.where(m2 > PROGRESS_DISTANCE_THRESHOLD, (p / m2.clamp_min(1e-12)).clamp(0.0, 1.0), torch.ones_like(p))
    pdms = (
        mult1
        * (PROGRESS_WEIGHT * ep + TTC_WEIGHT * raw["ttc"] + COMFORT_WEIGHT * raw["comfort"])
        / (PROGRESS_WEIGHT + TTC_WEIGHT + COMFORT_WEIGHT)
    )
    tlc = torch.ones_like(p)
    wsum = PROGRESS_WEIGHT + TTC_WEIGHT + LANE_KEEPING_WEIGHT + HISTORY_COMFORT_WEIGHT + EXTENDED_COMFORT_WEIGHT

    def epdms_of(m: dict[str, torch.Tensor]) -> torch.Tensor:
        return (
            m["nc"]
            * m["dac"]
            * m["ddc"]
            * tlc
            * (
                PROGRESS_WEIGHT * ep2
                + TTC_WEIGHT * m["ttc_v2"]
                + LANE_KEEPING_WEIGHT * m["lk"]
                + HISTORY_COMFORT_WEIGHT * raw["hc"]
                + EXTENDED_COMFORT_WEIGHT * raw["ec"]
            )
            / wsum
        )

    star = epdms_of(raw)
    if human is not None:
        filt = {
            k: torch.where(human[k] == 0, torch.ones_like(raw[k]), raw[k]) for k in ("nc", "dac", "ddc", "ttc_v2", "lk")
        }
        epdms = epdms_of(filt)
    else:
        epdms = star
    return {"ep": ep, "ep_v2": ep2, "pdms": pdms, "tlc": tlc, "epdms": epdms, "epdms_star": star}


def previous_frame_states(
    previous_scenes: ScoringContext | Sequence[Scene] | Any, previous_trajectories
) -> dict[str, torch.Tensor]:
    """Simulated states of the previous frame's plans (for EC): ``previous_scenes`` are the
    scenes 0.5 s earlier (same order), ``previous_trajectories (B, G or 1, T, 3)`` the plans made
    there, in their own ego frame. Returns a dict of ``(B, G or 1, S)`` tensors."""
    ctx = (
        previous_scenes if isinstance(previous_scenes, ScoringContext) else ScoringContext.from_scenes(previous_scenes)
    )
    return simulate_candidates(ctx, _as_trajectories(previous_trajectories, len(ctx)))


def score(
    scenes: ScoringContext | Sequence[Scene] | Any,
    trajectories,
    *,
    previous_states: dict | None = None,
    previous_plan: tuple | None = None,
    reference_progress=None,
    ep_mode: str = "reference",
    human_filter: bool = True,
    return_states: bool = False,
    fast: bool = False,
    sim_dtype: torch.dtype | None = None,
    reference: bool = False,
) -> PDMSResult:
    """Score ``trajectories (B, G, T, 3)`` (centre poses, ego frame) on ``B`` scenes.

    ``scenes``: a :class:`ScoringContext` (fastest when reused), a list of scenes, or a
    ``SceneBatch``. ``reference_progress (B,)`` overrides the scenes' cached EP reference
    (required when a scene's is NaN, unless ``ep_mode="group"``). ``previous_states``: the
    previous frame's simulated states for EC (see :func:`extended_comfort`); or pass
    ``previous_plan=(previous_scenes, previous_trajectories)`` and they are simulated here
    (:func:`previous_frame_states`). Without either, EC is 1. ``human_filter``:
    NAVSIM v2.2's filter for EPDMS. ``fast``: the :data:`FAST` settings (same sub-metrics;
    ``bench/scorer.py`` compares; runs on ``FAST["threads"]`` intra-op threads). ``sim_dtype``
    overrides the simulation precision (experiments).
    ``reference``: the step-by-step float64 reference path (same sub-metrics, slower; see :data:`FAST`).
    Runs on the context's device (``ScoringContext.from_scenes(..., device="cuda")``).
    Returns a :class:`PDMSResult` of ``(B, G)`` tensors.
    """
    if sim_dtype is not None and sim_dtype not in (torch.float32, torch.float64):
        raise ValueError(f"score: sim_dtype must be torch.float32 or torch.float64, got {sim_dtype}")
    ctx = scenes if isinstance(scenes, ScoringContext) else ScoringContext.from_scenes(scenes)
    traj = _as_trajectories(trajectories, len(ctx)).to(ctx.length.device)
    ref = None
    if ep_mode == "reference":
        ref = (
            ctx.reference_progress
            if reference_progress is None
            else torch.as_tensor(reference_progress, dtype=torch.float64, device=ctx.length.device)
        )
        if ref.shape != (len(ctx),):
            raise ValueError(f"score: reference_progress has shape {tuple(ref.shape)}, expected ({len(ctx)},)")
        if reference_progress is not None and not bool((torch.isfinite(ref) & (ref >= 0)).all()):
            i = int(torch.nonzero(~(torch.isfinite(ref) & (ref >= 0)))[0, 0])
            raise ValueError(
                f"score: reference_progress must be finite metres >= 0 (the reference planner's progress), "
                f"got {float(ref[i])!r} for scene {i}"
            )
        if not torch.isfinite(ref).all():
            bad = [ctx.scenes[i].scene_id for i in torch.nonzero(~torch.isfinite(ref))[:, 0].tolist()[:3]]
            raise ValueError(
                f"score: reference_progress is NaN for scene(s) {bad}; run "
                "coworld_rl.rewards.metric_cache(scenes) first or pass reference_progress="
            )
    if previous_plan is not None:
        if previous_states is not None:
            raise ValueError("score: pass previous_states or previous_plan, not both")
        previous_states = previous_frame_states(*previous_plan)
    threads = torch.get_num_threads()
    want = FAST["threads"] if fast and FAST["threads"] else threads
    if want != threads:
        torch.set_num_threads(want)
    if fast and not reference and FAST["keep_heap"]:
        keep_freed_heap(FAST["keep_heap"])
    try:
        n_procs = FAST["workers"] if fast and not reference else 1
        if n_procs > 1 and traj.shape[1] >= n_procs and traj.shape[0] * traj.shape[1] >= FAST["min_parallel"]:
            raw = parallel_raw(ctx, traj, previous_states, return_states, sim_dtype, n_procs, _chunked_raw, FAST)
        else:
            raw = _chunked_raw(ctx, traj, previous_states, return_states, fast, sim_dtype, reference)
    finally:
        if want != threads:
            torch.set_num_threads(threads)
    human_filter = human_filter and not ctx.extras.get("no_expert", False)  # from_arrays without an expert plan
    agg = aggregate(raw, ref, _human_metrics(ctx) if human_filter else None, ep_mode)
    vals = {k: raw[k] for k in ("nc", "dac", "ddc", "ttc", "comfort", "lk", "hc", "ec", "progress", "ttc_v2")}
    vals.update(agg)
    return PDMSResult(**vals, states=raw.get("states"))
