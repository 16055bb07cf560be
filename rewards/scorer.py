"""NAVSIM v1.1 PDMS and v2 EPDMS, batched over scenes x candidates in torch (pdms_report.md §1, §4).

``score(scenes_or_context, trajectories (B, G, T, 3)) -> PDMSResult`` of ``(B, G)`` tensors.

Pipeline per candidate (all candidates at once): centre-pose plan -> rear-axle reference at 10 Hz
-> LQR + kinematic bicycle (:mod:`coworld_rl.rewards.simulate`) -> 41 states -> sub-metrics
against the logged (non-reactive) agents and the lane map -> aggregation.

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

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
from typing import Any, Sequence

import numpy as np
import torch

from coworld_rl.types import S_STATES, T_PLAN, Scene
from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.geometry import boxes_intersect, box_corners, cos_angle_to, lane_bits, lane_membership
from coworld_rl.rewards.savgol import savgol
from coworld_rl.rewards.subcells import lane_bits_fast, subcell_table
from coworld_rl.rewards.simulate import STATE_KEYS, reference_poses, simulate, simulate_reference

# --- NAVSIM scorer constants (PDMScorerConfig, v1 L35-58 / v2 L40-73) -------------------------
PROGRESS_WEIGHT, TTC_WEIGHT, COMFORT_WEIGHT = 5.0, 5.0, 2.0
LANE_KEEPING_WEIGHT, HISTORY_COMFORT_WEIGHT, EXTENDED_COMFORT_WEIGHT = 2.0, 2.0, 2.0
PROGRESS_DISTANCE_THRESHOLD = 5.0
STOPPED_EGO_SPEED = 0.05  # NC: STOPPED_EGO
TTC_STOPPED_SPEED = 5e-3
TTC_OFFSETS = (0, 3, 6, 9)  # 0, 0.3, 0.6, 0.9 s
TTC_V2_LAST_STEP = 31
DDC_HORIZON = 10
DDC_COMPLIANCE, DDC_VIOLATION = 2.0, 6.0
LK_STEPS = 20
COS_AHEAD = math.cos(math.radians(30.0))
COS_BEHIND = math.cos(math.radians(150.0))
# comfort bounds (pdm_comfort_metrics.py)
LON_ACC = (-4.05, 2.40)
LAT_ACC = 4.89
JERK = 8.37
LON_JERK = 4.13
YAW_ACC = 1.93
YAW_RATE = 0.95
EC_LIMITS = {"acc": 0.7, "jerk": 0.5, "yaw_rate": 0.1, "yaw_acc": 0.1}
DT = 0.1
CANDIDATE_CHUNK = 1024
"""Candidates simulated and checked at once (bounds memory; results do not depend on it)."""
FAST = {"chunk": 4096, "sim_dtype": torch.float64}
"""``score(..., fast=True)``: larger candidate chunks (fewer, longer tensor ops; on the 2-core CPU
1k-16k chunks timed the same) and the tracker / bicycle precision. A float32 simulation flipped no
pass/fail sub-metric on the tiny test split (``bench/scorer.py --check-float32 4``) but was not
measurably faster on the 2-core CPU, so it stays float64; ``score(..., sim_dtype=torch.float32)``
tries it (e.g. on a GPU).

The reference path, ``score(..., reference=True)``, runs NAVSIM's step-by-step tracker loop
(:func:`~coworld_rl.rewards.simulate.simulate_reference`) and tests every state of every broad-phase
candidate/agent pair (:func:`_contacts`); the default path runs the fused tracker loop and the
windowed contact test. They agree on every sub-metric (``bench/scorer.py --check-reference 16``:
669 challenging test scenes x 16 candidates, 0 of 139,152 values differ, largest difference
2.8e-14); ``tests/test_scorer_speed_equiv.py`` checks it in CI."""

METRIC_KEYS = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "pdms", "lk", "hc", "ec", "epdms")
"""The sub-metrics and aggregates every consumer reads (summary.json, rewards)."""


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


def simulate_candidates(ctx: ScoringContext, traj: torch.Tensor, dtype: torch.dtype = torch.float64,
                        reference: bool = False) -> dict[str, torch.Tensor]:
    """``traj (B, G, T, 3)`` centre poses -> simulated rear-axle states, dict of ``(B, G, S)``
    float64. ``dtype`` is the precision the tracker and bicycle run in (see :data:`FAST`);
    ``reference``: NAVSIM's step-by-step form (:func:`~coworld_rl.rewards.simulate.simulate_reference`)."""
    b, g = traj.shape[:2]
    traj = traj.to(dtype)
    rep = lambda x: x[:, None].expand(b, g).reshape(-1).to(dtype)  # noqa: E731
    offset = rep(ctx.length / 2)
    ref = reference_poses(traj.reshape(b * g, T_PLAN, 3), offset)
    zero = torch.zeros_like(offset)
    init = {key: zero for key in STATE_KEYS}
    init.update(x=-offset, vx=rep(ctx.v0), ax=rep(ctx.ax0), ay=rep(ctx.ay0), steering=rep(ctx.steering0),
                yaw_rate=rep(ctx.yaw_rate0))
    states = (simulate_reference if reference else simulate)(ref, init, rep(ctx.length))
    return {k: v.reshape(b, g, -1).to(torch.float64) for k, v in states.items()}


# ============================================================================== map queries
def _lane_hits(grid: dict, px: torch.Tensor, py: torch.Tensor, n_lanes: int) -> torch.Tensor:
    """``px, py (B, Q)`` -> ``(B, Q, n_lanes)`` bool: which lanes' areas contain each point."""
    return lane_membership(grid, px, py)[..., :n_lanes]


def ego_geometry(ctx: ScoringContext, st: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Centre, rear axle, speed and box of every state: ``(B, G, S)`` tensors, corners ``(B, G, S, 4, 2)``."""
    d = (ctx.length / 2)[:, None, None]
    c, s = torch.cos(st["heading"]), torch.sin(st["heading"])
    cx, cy = st["x"] + d * c, st["y"] + d * s
    corners = box_corners(cx, cy, st["heading"], ctx.length[:, None, None], ctx.width[:, None, None])
    return {"cx": cx, "cy": cy, "rx": st["x"], "ry": st["y"], "h": st["heading"], "cos": c, "sin": s,
            "speed": torch.hypot(st["vx"], st["vy"]), "corners": corners}


def _grid_bits(ctx: ScoringContext, name: str, px: torch.Tensor, py: torch.Tensor, fast: bool) -> torch.Tensor:
    """Lane bitmasks ``(B, Q)`` of points ``(B, Q)`` on the context's grid ``name`` (``"lanes"`` or
    ``"centerline_grid"``); ``fast``: through the sub-cell table (same values, built once per
    context: worth it only when many candidates are scored, hence the fast path only)."""
    grid = getattr(ctx, name)
    if not fast:
        return lane_bits(grid, px, py)
    key = ("subcells", name)
    if key not in ctx.extras:
        ctx.extras[key] = subcell_table(grid)
    return lane_bits_fast(grid, ctx.extras[key], px, py)


def area_flags(ctx: ScoringContext, geo: dict[str, torch.Tensor], fast: bool = False) -> dict[str, torch.Tensor]:
    """NAVSIM ``_calculate_ego_area`` per state (pdms_report §4.0), ``(B, G, S)`` bool each:
    ``non_drivable``, ``multiple_lanes``, ``oncoming`` (centre in no route lane), ``centre_junction``,
    ``rear_junction``. ``fast``: lane sets through the sub-cell table (:mod:`~coworld_rl.rewards.subcells`)."""
    b, g, s = geo["cx"].shape
    pts = torch.cat([geo["corners"], torch.stack([geo["cx"], geo["cy"]], -1)[..., None, :],
                     torch.stack([geo["rx"], geo["ry"]], -1)[..., None, :]], -2)  # (B, G, S, 6, 2)
    n_lanes = ctx.lane_on_route.shape[1]
    px, py = pts[..., 0].reshape(b, -1), pts[..., 1].reshape(b, -1)
    if "inside_bits" in ctx.lanes:  # lane sets as bitmasks: set algebra with integer ops
        m = _grid_bits(ctx, "lanes", px, py, fast).reshape(b, g, s, 6)
        shifts = torch.arange(n_lanes, device=m.device)
        route = (ctx.lane_on_route.long() << shifts).sum(-1)[:, None, None]
        junction = (ctx.lane_in_junction.long() << shifts).sum(-1)[:, None, None]
        c0, c1, c2, c3, centre, rear = m.unbind(-1)
        any_c, all_c = c0 | c1 | c2 | c3, c0 & c1 & c2 & c3
        return {
            "non_drivable": (c0 == 0) | (c1 == 0) | (c2 == 0) | (c3 == 0),
            "multiple_lanes": ((any_c & (any_c - 1)) != 0) & (all_c == 0),
            "oncoming": (centre & route) == 0,
            "centre_junction": (centre & junction) != 0,
            "rear_junction": (rear & junction) != 0,
        }
    hits = _lane_hits(ctx.lanes, px, py, n_lanes).reshape(b, g, s, 6, n_lanes)
    corners = hits[..., :4, :]
    in_any = corners.any(-1)                                     # (B, G, S, 4)
    any_corner = corners.any(-2)                                 # (B, G, S, L)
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


# ============================================================================== collisions
def candidate_agent_pairs(ctx: ScoringContext, geo: dict[str, torch.Tensor]) -> tuple[torch.Tensor, ...]:
    """Broad phase: the (scene, candidate, agent) triples whose swept bounding boxes overlap (the
    ego over its 41 states and their 0.9 s TTC projections, the agent over its 50 frames). Only
    these can ever touch; returns index tensors ``(tb, tg, tn)``."""
    b, g, s = geo["cx"].shape
    reach = TTC_OFFSETS[-1] * DT * geo["speed"]
    px, py = geo["cx"] + reach * geo["cos"], geo["cy"] + reach * geo["sin"]
    r_e = (0.5 * torch.hypot(ctx.length, ctx.width))[:, None]
    ex0 = torch.minimum(geo["cx"].amin(-1), px.amin(-1)) - r_e
    ex1 = torch.maximum(geo["cx"].amax(-1), px.amax(-1)) + r_e
    ey0 = torch.minimum(geo["cy"].amin(-1), py.amin(-1)) - r_e
    ey1 = torch.maximum(geo["cy"].amax(-1), py.amax(-1)) + r_e               # (B, G)
    ag, valid = ctx.agents, ctx.agents_valid                                # (B, F, N, 5), (B, F, N)
    r_a = 0.5 * torch.hypot(ag[..., 3], ag[..., 4])
    big = torch.finfo(ag.dtype).max
    ax0 = torch.where(valid, ag[..., 0] - r_a, torch.full_like(r_a, big)).amin(1)
    ax1 = torch.where(valid, ag[..., 0] + r_a, torch.full_like(r_a, -big)).amax(1)
    ay0 = torch.where(valid, ag[..., 1] - r_a, torch.full_like(r_a, big)).amin(1)
    ay1 = torch.where(valid, ag[..., 1] + r_a, torch.full_like(r_a, -big)).amax(1)  # (B, N)
    near = ((ex0[..., None] <= ax1[:, None]) & (ax0[:, None] <= ex1[..., None])
            & (ey0[..., None] <= ay1[:, None]) & (ay0[:, None] <= ey1[..., None]))
    return near.nonzero(as_tuple=True)


def _agent_frame_tables(ctx: ScoringContext, s: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Per-scene work, done once per context: agent centre x, y and bounding radius at frame
    t + k for every state t and TTC offset k, float32 ``(B, N, S, 4)`` each (invalid frames far
    away), so the contact broad phase is one gather per candidate/agent pair."""
    key = ("ttc_tables", s)
    if key not in ctx.extras:
        f32 = torch.float32
        frame = torch.arange(s, device=ctx.agents.device)[:, None] + torch.tensor(TTC_OFFSETS, device=ctx.agents.device)[None]
        far = torch.full_like(ctx.agents[..., 0], 1e9)
        agx = torch.where(ctx.agents_valid, ctx.agents[..., 0], far).to(f32).transpose(1, 2)[:, :, frame]
        agy = torch.where(ctx.agents_valid, ctx.agents[..., 1], far).to(f32).transpose(1, 2)[:, :, frame]
        r_a = (0.5 * torch.hypot(ctx.agents[..., 3], ctx.agents[..., 4])).to(f32).transpose(1, 2)[:, :, frame]
        ctx.extras[key] = (agx.contiguous(), agy.contiguous(), r_a.contiguous())
    return ctx.extras[key]


def _contacts(ctx: ScoringContext, geo: dict[str, torch.Tensor], tb, tg, tn) -> torch.Tensor:
    """``(P, S, 4)`` bool for the P candidate/agent triples: the ego box at state t shifted by
    k * speed * heading (k = 0, 0.3, 0.6, 0.9 s) intersects the agent at frame t + k.

    Broad phase by bounding circles in float32 (with a 1 cm margin, so it only ever keeps extra
    pairs), exact float64 SAT on the pairs it keeps."""
    s = geo["cx"].shape[-1]
    dev = geo["cx"].device
    f32 = torch.float32
    k_steps = torch.tensor(TTC_OFFSETS, device=dev)
    delta = k_steps.to(torch.float64) * DT
    # ego box centres at state t projected k * 0.1 s ahead, once per candidate: (B, G, S, 4)
    shift = geo["speed"].to(f32)[..., None] * delta.to(f32)
    ex = (geo["cx"].to(f32)[..., None] + shift * geo["cos"].to(f32)[..., None])[tb, tg]
    ey = (geo["cy"].to(f32)[..., None] + shift * geo["sin"].to(f32)[..., None])[tb, tg]   # (P, S, 4)
    agx, agy, r_a = (v[tb, tn] for v in _agent_frame_tables(ctx, s))                       # (P, S, 4)
    r_e = (0.5 * torch.hypot(ctx.length, ctx.width)).to(f32)[tb][:, None, None]
    dx, dy = agx - ex, agy - ey
    near = dx * dx + dy * dy <= (r_e + r_a + 0.01) ** 2
    idx = near.nonzero(as_tuple=True)
    out = torch.zeros_like(near)
    if idx[0].numel():
        ip, it, ik = idx
        bb, gg = tb[ip], tg[ip]
        sh = geo["speed"][bb, gg, it] * delta[ik]
        a = ctx.agents[bb, it + k_steps[ik], tn[ip]]
        out[idx] = boxes_intersect(geo["cx"][bb, gg, it] + sh * geo["cos"][bb, gg, it], geo["cy"][bb, gg, it] + sh * geo["sin"][bb, gg, it],
                                   geo["h"][bb, gg, it], ctx.length[bb], ctx.width[bb], a[:, 0], a[:, 1], a[:, 2], a[:, 3], a[:, 4])
    return out


CONTACT_WINDOW = 8
"""States per time window of the windowed contact broad phase (:func:`_windowed_contacts`)."""
WINDOW_MARGIN = 0.05
"""Metres added to the window bounding boxes: more than the 1 cm circle margin plus float32
rounding, so the window test only ever keeps extra pairs (the contacts equal the full test's)."""


def _window_reduce(x: torch.Tensor, s: int, ws: int, reduce: str) -> torch.Tensor:
    """``x (..., S, K)`` -> ``(..., W)``: min or max over the states of each window of ``ws``
    states (and over K); the last window is padded with the last state."""
    w = -(-s // ws)
    pad = w * ws - s
    if pad:
        x = torch.cat([x, x[..., -1:, :].expand(*x.shape[:-2], pad, x.shape[-1])], -2)
    x = x.reshape(*x.shape[:-2], w, ws * x.shape[-1])
    return x.amin(-1) if reduce == "min" else x.amax(-1)


def _agent_window_bounds(ctx: ScoringContext, s: int, ws: int) -> torch.Tensor:
    """Per-scene, cached: the agents' bounding box (centre +- bounding radius) over the frames
    ``t + k`` of each window's states t and TTC offsets k, ``(4, B, N, W)`` float64 (x0, x1, y0,
    y1; empty windows inverted)."""
    key = ("agent_windows", s, ws)
    if key not in ctx.extras:
        dev = ctx.agents.device
        frame = torch.arange(s, device=dev)[:, None] + torch.tensor(TTC_OFFSETS, device=dev)[None]   # (S, 4)
        ag = ctx.agents.transpose(1, 2)[:, :, frame]                                   # (B, N, S, 4, 5)
        valid = ctx.agents_valid.transpose(1, 2)[:, :, frame]
        r_a = 0.5 * torch.hypot(ag[..., 3], ag[..., 4])
        big = torch.finfo(torch.float64).max
        out = []
        for col in (0, 1):
            lo = torch.where(valid, ag[..., col] - r_a, big)
            hi = torch.where(valid, ag[..., col] + r_a, -big)
            out += [_window_reduce(lo, s, ws, "min"), _window_reduce(hi, s, ws, "max")]
        ctx.extras[key] = torch.stack(out)
    return ctx.extras[key]


def _ego_projection_tables(geo: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Ego box centres at every state t projected k * 0.1 s ahead (k in :data:`TTC_OFFSETS`), in
    the float32 arithmetic of :func:`_contacts`: ``x, y (B G S, 4)`` (one row per state), and the
    heading's ``cos, sin (B G S,)`` in float32."""
    f32 = torch.float32
    delta = (torch.tensor(TTC_OFFSETS, device=geo["cx"].device, dtype=torch.float64) * DT).to(f32)
    shift = geo["speed"].to(f32).reshape(-1, 1) * delta
    cos, sin = geo["cos"].to(f32).reshape(-1), geo["sin"].to(f32).reshape(-1)
    return (geo["cx"].to(f32).reshape(-1, 1) + shift * cos[:, None], geo["cy"].to(f32).reshape(-1, 1) + shift * sin[:, None],
            cos, sin)


def _windowed_contacts(ctx: ScoringContext, geo: dict[str, torch.Tensor], tb, tg, tn) -> tuple[torch.Tensor, ...]:
    """:func:`_contacts` with a second broad phase per time window, keeping only the touching pairs.

    For each candidate/agent pair and window of :data:`CONTACT_WINDOW` states, the ego's box
    centres (and their 0.9 s projections) and the agent's frames get a bounding box; only the
    overlapping (pair, window) cells go to the per-state circle test and then to the exact SAT,
    in the same float32 / float64 arithmetic as :func:`_contacts`, so the contacts are equal.
    Returns ``(tb, tg, tn, contact (P', S, 4))`` for the P' pairs that touch at least once (the
    others never count for NC or TTC)."""
    b, g, s = geo["cx"].shape
    dev = geo["cx"].device
    ws = CONTACT_WINDOW
    reach = TTC_OFFSETS[-1] * DT * geo["speed"]
    r_e = (0.5 * torch.hypot(ctx.length, ctx.width))[:, None, None] + WINDOW_MARGIN
    ego = []
    for c, u in (("cx", "cos"), ("cy", "sin")):
        both = torch.stack([geo[c], geo[c] + reach * geo[u]], -1)                          # (B, G, S, 2)
        ego += [_window_reduce(both, s, ws, "min") - r_e, _window_reduce(both, s, ws, "max") + r_e]
    e = torch.stack(ego)[:, tb, tg]                                                         # (4, P, W)
    a = _agent_window_bounds(ctx, s, ws)[:, tb, tn]
    ip, iw = ((e[0] <= a[1]) & (a[0] <= e[1]) & (e[2] <= a[3]) & (a[2] <= e[3])).nonzero(as_tuple=True)
    empty = torch.zeros(0, dtype=torch.int64, device=dev)
    if not ip.numel():
        return empty, empty, empty, torch.zeros(0, s, len(TTC_OFFSETS), dtype=torch.bool, device=dev)
    n_ag = ctx.agents.shape[2]
    t = (iw[:, None] * ws + torch.arange(ws, device=dev)).reshape(-1)                   # (Q ws,)
    t_ok = t < s
    tc = t.clamp(max=s - 1)
    qb = tb[ip].repeat_interleave(ws)
    ego_rows = (qb * g + tg[ip].repeat_interleave(ws)) * s + tc
    agent_rows = (qb * n_ag + tn[ip].repeat_interleave(ws)) * s + tc
    ex, ey, e_cos, e_sin = _ego_projection_tables(geo)
    ex, ey = ex.index_select(0, ego_rows), ey.index_select(0, ego_rows)                  # (Q ws, 4) float32
    e_cos, e_sin = e_cos.index_select(0, ego_rows)[:, None], e_sin.index_select(0, ego_rows)[:, None]
    agx, agy, r_a = (v.view(-1, len(TTC_OFFSETS)).index_select(0, agent_rows) for v in _agent_frame_tables(ctx, s))
    size = torch.stack([ctx.length, ctx.width, 0.5 * torch.hypot(ctx.length, ctx.width)], -1).to(torch.float32)
    half_l, half_w, r_c = (0.5 * size[:, :2]).index_select(0, qb).unbind(-1) + (size[:, 2].index_select(0, qb),)
    dx, dy = agx.sub_(ex), agy.sub_(ey)
    r_a.add_(0.01)
    # necessary for the SAT to pass (1 cm margin over float32 rounding): bounding circles
    # apart, or the agent's bounding circle past the ego box along the ego's own axes
    near = (dx * dx).addcmul_(dy, dy) <= (r_c[:, None] + r_a).square_()
    near &= t_ok[:, None]
    near &= (dx * e_cos).addcmul_(dy, e_sin).abs_() <= half_l[:, None] + r_a
    near &= (dy * e_cos).addcmul_(dx, e_sin, value=-1.0).abs_() <= half_w[:, None] + r_a
    iq, ik = near.nonzero(as_tuple=True)
    pp, st = ip[iq // ws], t[iq]
    bb = tb[pp]
    rows = ((bb * g + tg[pp]) * s + st)
    cx, cy, hh, sp, cs, sn = torch.stack([geo[k].reshape(-1) for k in ("cx", "cy", "h", "speed", "cos", "sin")]
                                         ).index_select(1, rows).unbind(0)
    delta = torch.tensor(TTC_OFFSETS, device=dev, dtype=torch.float64) * DT
    k_steps = torch.tensor(TTC_OFFSETS, device=dev)
    sh = sp * delta[ik]
    ag = ctx.agents[bb, st + k_steps[ik], tn[pp]]
    hit = boxes_intersect(cx + sh * cs, cy + sh * sn, hh, ctx.length[bb], ctx.width[bb],
                          ag[:, 0], ag[:, 1], ag[:, 2], ag[:, 3], ag[:, 4])
    # the contact table only for the pairs that touch (few): pair index -> row of the table
    pair = ip[iq[hit] // ws]
    keep, row = torch.unique(pair, sorted=True, return_inverse=True)
    contact = torch.zeros(len(keep), s, len(TTC_OFFSETS), dtype=torch.bool, device=dev)
    contact[row, st[hit], ik[hit]] = True
    return tb[keep], tg[keep], tn[keep], contact


def _first_true(mask: torch.Tensor, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(any, index of the first True) along ``dim``."""
    return mask.any(dim), mask.to(torch.uint8).argmax(dim)


def collision_metrics(ctx: ScoringContext, geo: dict[str, torch.Tensor], flags: dict[str, torch.Tensor],
                      reference: bool = False) -> dict[str, torch.Tensor]:
    """NC (§4.1) and TTC v1/v2 (§4.6) with NAVSIM's first-contact rules, ``(B, G)`` each.

    Per (candidate, agent): NC counts the agent iff its *first* contact is at fault; TTC fails iff
    its first non-skipped projected contact, in (t, k) order, is ahead (or not behind while the
    ego straddles lanes / is off road / has its rear axle in a junction). Equivalent to NAVSIM's
    sequential loops with ignore lists (the loop reference keeps those). ``reference``: test
    every state of every broad-phase pair (:func:`_contacts`) instead of the windowed test."""
    b, g, s = geo["cx"].shape
    dev = geo["cx"].device
    tb, tg, tn = candidate_agent_pairs(ctx, geo)
    ones = torch.ones(b, g, dtype=torch.float64, device=dev)
    if tb.numel() and not reference:
        tb, tg, tn, contact = _windowed_contacts(ctx, geo, tb, tg, tn)
    elif tb.numel():
        contact = _contacts(ctx, geo, tb, tg, tn)                                    # (P, S, 4)
    if tb.numel() == 0:
        return {"nc": ones, "ttc": ones.clone(), "ttc_v2": ones.clone()}
    lateral_fault = flags["multiple_lanes"] | flags["non_drivable"]
    # --- NC: classify each agent's first contact ---
    has, tf = _first_true(contact[..., 0], 1)                                        # (P,)
    agent = ctx.agents[tb, tf, tn]                                                   # (P, 5)
    h = geo["h"][tb, tg, tf]
    cos_h, sin_h = torch.cos(h), torch.sin(h)
    behind = cos_angle_to(cos_h, sin_h, geo["rx"][tb, tg, tf], geo["ry"][tb, tg, tf], agent[:, 0], agent[:, 1]) < COS_BEHIND
    half = ctx.length[tb] / 2
    bx, by = geo["cx"][tb, tg, tf] + half * cos_h, geo["cy"][tb, tg, tf] + half * sin_h
    front = boxes_intersect(bx, by, h, torch.zeros_like(bx), ctx.width[tb],
                            agent[:, 0], agent[:, 1], agent[:, 2], agent[:, 3], agent[:, 4])
    stopped_ego = geo["speed"][tb, tg, tf] <= STOPPED_EGO_SPEED
    at_fault = has & ~stopped_ego & (ctx.agent_stopped[tb, tn] | (~behind & (front | lateral_fault[tb, tg, tf])))

    def to_score(fail: torch.Tensor) -> torch.Tensor:
        count = torch.zeros(b, g, dtype=torch.float64, device=dev).index_put_((tb, tg), fail.to(torch.float64), accumulate=True)
        return torch.where(count > 0, 0.0, 1.0).to(torch.float64)

    # --- TTC: each agent's first non-skipped event in (t, k) order ---
    moving = (geo["speed"][tb, tg] >= TTC_STOPPED_SPEED)[..., None]                 # (P, S, 1)
    events = contact & moving
    ttc_flag = lateral_fault | flags["rear_junction"]
    offsets = torch.tensor(TTC_OFFSETS, device=dev)

    def ttc(last_step: int) -> torch.Tensor:
        has_e, e = _first_true(events[:, :last_step + 1].reshape(len(tb), -1), 1)
        t_e, k_e = e // len(TTC_OFFSETS), e % len(TTC_OFFSETS)
        ag = ctx.agents[tb, t_e + offsets[k_e], tn]
        he = geo["h"][tb, tg, t_e]
        cosv = cos_angle_to(torch.cos(he), torch.sin(he), geo["rx"][tb, tg, t_e], geo["ry"][tb, tg, t_e], ag[:, 0], ag[:, 1])
        return to_score(has_e & ((cosv > COS_AHEAD) | (ttc_flag[tb, tg, t_e] & (cosv >= COS_BEHIND))))

    return {"nc": to_score(at_fault), "ttc": ttc(s - 1), "ttc_v2": ttc(min(TTC_V2_LAST_STEP, s - 1))}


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


def driving_direction(geo: dict[str, torch.Tensor], flags: dict[str, torch.Tensor]) -> torch.Tensor:
    """DDC (v2, §4.3): ``(B, G)`` in {0, 0.5, 1}."""
    step = torch.hypot(torch.diff(geo["cx"], dim=-1), torch.diff(geo["cy"], dim=-1))
    step = torch.cat([torch.zeros_like(step[..., :1]), step], -1)
    step = step * (flags["oncoming"] & ~flags["centre_junction"])
    csum = torch.cumsum(step, -1)
    lagged = torch.cat([torch.zeros_like(csum[..., :DDC_HORIZON + 1]), csum[..., :-(DDC_HORIZON + 1)]], -1)
    worst = (csum - lagged).amax(-1)
    return torch.where(worst < DDC_COMPLIANCE, 1.0, torch.where(worst < DDC_VIOLATION, 0.5, 0.0)).to(torch.float64)


def lane_keeping(ctx: ScoringContext, geo: dict[str, torch.Tensor], flags: dict[str, torch.Tensor],
                 fast: bool = False) -> torch.Tensor:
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


# ============================================================================== comfort
def phase_unwrap(h: torch.Tensor) -> torch.Tensor:
    """NAVSIM ``_phase_unwrap``: ``h - 2 pi cumsum(round(diff(h) / 2 pi))``."""
    adj = torch.cumsum(torch.round(torch.diff(h, dim=-1) / (2 * math.pi)), -1)
    return h - 2 * math.pi * torch.cat([torch.zeros_like(h[..., :1]), adj], -1)


def _within(x: torch.Tensor, lo: float, hi: float) -> torch.Tensor:
    return ((x > lo) & (x < hi)).all(-1)


def comfort_v1(ax: torch.Tensor, ay: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """v1 comfort (§4.7) on ``(..., n)`` signals -> ``(...)`` float64 in {0, 1}."""
    n = ax.shape[-1]
    lon = savgol(ax, n, 2)
    lat = savgol(ay, n, 2)
    jerk = savgol(savgol(torch.hypot(ax, ay), 8, 2), n, 2, deriv=1, delta=DT)
    lon_jerk = savgol(savgol(ax, 8, 2), n, 2, deriv=1, delta=DT)
    yaw = phase_unwrap(heading)
    yaw_acc = savgol(yaw, 5, 3, deriv=2, delta=DT)   # window 5: NAVSIM drops the caller's window
    yaw_rate = savgol(yaw, 5, 2, deriv=1, delta=DT)
    ok = (_within(lon, *LON_ACC) & _within(lat, -LAT_ACC, LAT_ACC) & _within(jerk, -JERK, JERK)
          & _within(lon_jerk, -LON_JERK, LON_JERK) & _within(yaw_acc, -YAW_ACC, YAW_ACC)
          & _within(yaw_rate, -YAW_RATE, YAW_RATE))
    return ok.to(torch.float64)


def comfort_v2(ax, ay, heading, yaw_rate, yaw_acc, rear_to_centre) -> torch.Tensor:
    """v2 comfort (history comfort's check, §4.8) on ``(..., n)`` signals -> ``(...)`` in {0, 1}.
    Longitudinal acceleration is NAVSIM's "centre" value ``ax + d w^2 + d alpha`` (its sign
    convention, kept), lateral is ``ay``; windows 8 / 15 / 5."""
    d = rear_to_centre[..., None]
    ax_c = ax + d * yaw_rate**2 + d * yaw_acc
    lon = savgol(ax_c, 8, 2)
    lat = savgol(ay, 8, 2)
    jerk = savgol(savgol(torch.hypot(ax, ay), 8, 2), 15, 2, deriv=1, delta=DT)
    lon_jerk = savgol(savgol(ax_c, 8, 2), 15, 2, deriv=1, delta=DT)
    yaw = phase_unwrap(heading)
    y_acc = savgol(yaw, 5, 3, deriv=2, delta=DT)
    y_rate = savgol(yaw, 5, 2, deriv=1, delta=DT)
    ok = (_within(lon, *LON_ACC) & _within(lat, -LAT_ACC, LAT_ACC) & _within(jerk, -JERK, JERK)
          & _within(lon_jerk, -LON_JERK, LON_JERK) & _within(y_acc, -YAW_ACC, YAW_ACC)
          & _within(y_rate, -YAW_RATE, YAW_RATE))
    return ok.to(torch.float64)


def history_comfort(ctx: ScoringContext, st: dict[str, torch.Tensor]) -> torch.Tensor:
    """HC (§4.8): v2 comfort over the 14 past states + the 41 simulated states, ``(B, G)``."""
    b, g, _ = st["ax"].shape
    cat = {k: torch.cat([ctx.past[k][:, None].expand(b, g, -1), st[key]], -1)
           for k, key in (("heading", "heading"), ("ax", "ax"), ("ay", "ay"), ("yaw_rate", "yaw_rate"), ("yaw_acc", "yaw_acc"))}
    # the past headings live in the same (current ego) frame as the simulated ones
    return comfort_v2(cat["ax"], cat["ay"], cat["heading"], cat["yaw_rate"], cat["yaw_acc"],
                      (ctx.length / 2)[:, None].expand(b, g))


def _ec_features(ax, ay, heading) -> dict[str, torch.Tensor]:
    acc = savgol(torch.hypot(ax, ay), 8, 2)
    yaw = phase_unwrap(heading)
    return {"acc": acc, "jerk": savgol(acc, 15, 2, deriv=1, delta=DT),
            "yaw_rate": savgol(yaw, 5, 2, deriv=1, delta=DT), "yaw_acc": savgol(yaw, 5, 2, deriv=2, delta=DT)}


def extended_comfort(st: dict[str, torch.Tensor], prev: dict[str, torch.Tensor] | None, overlap_shift: int = 5) -> torch.Tensor:
    """EC (§4.9): RMS differences of acceleration, jerk, yaw rate and yaw acceleration between
    this frame's states ``[:-5]`` and the previous frame's ``[5:]`` (0.5 s earlier). ``prev``: dict
    with ``ax, ay, heading`` of shape ``(B, G or 1, S)`` (e.g. the previous frame's
    ``PDMSResult.states``); None gives 1. The four features do not change under a rigid change of
    frame, so the previous states may stay in the previous frame's ego frame."""
    b, g, s = st["ax"].shape
    if prev is None:
        return torch.ones(b, g, dtype=torch.float64, device=st["ax"].device)
    for k in ("ax", "ay", "heading"):
        if k not in prev:
            raise ValueError(f"score: previous_states lacks key {k!r}")
        if prev[k].dim() != 3 or prev[k].shape[0] != b or prev[k].shape[1] not in (1, g) or prev[k].shape[2] != s:
            raise ValueError(f"score: previous_states[{k!r}] has shape {tuple(prev[k].shape)}, expected ({b}, {g} or 1, {s})")
    cur = _ec_features(st["ax"][..., :-overlap_shift], st["ay"][..., :-overlap_shift], st["heading"][..., :-overlap_shift])
    p = {k: torch.as_tensor(prev[k], dtype=torch.float64, device=st["ax"].device)[..., overlap_shift:].expand(b, g, -1)
         for k in ("ax", "ay", "heading")}
    old = _ec_features(p["ax"], p["ay"], p["heading"])
    ok = torch.ones(b, g, dtype=torch.bool, device=st["ax"].device)
    for k, limit in EC_LIMITS.items():
        ok &= torch.sqrt(((cur[k] - old[k]) ** 2).mean(-1)) <= limit
    return ok.to(torch.float64)


# ============================================================================== per-candidate metrics
def raw_metrics(ctx: ScoringContext, traj: torch.Tensor, previous_states: dict | None = None,
                keep_states: bool = False, sim_dtype: torch.dtype = torch.float64,
                reference: bool = False, fast: bool = False) -> dict[str, torch.Tensor]:
    """Every sub-metric before aggregation, ``(B, G)`` each, for validated plans ``(B, G, T, 3)``.
    ``reference``: the step-by-step simulation and the full contact test (see :func:`score`);
    ``fast``: the :data:`FAST` lookups (same values)."""
    fast = fast and not reference
    st = simulate_candidates(ctx, traj, sim_dtype, reference)
    geo = ego_geometry(ctx, st)
    flags = area_flags(ctx, geo, fast)
    out = collision_metrics(ctx, geo, flags, reference)
    out["dac"] = (~flags["non_drivable"].any(-1)).to(torch.float64)
    out["ddc"] = driving_direction(geo, flags)
    b, g, s = geo["cx"].shape
    # state 0 is the same for every candidate of a scene: project it once per scene
    start = progress_along(ctx, geo["cx"][:, :1, 0], geo["cy"][:, :1, 0])                   # (B, 1)
    end = progress_along(ctx, geo["cx"][..., -1], geo["cy"][..., -1])                       # (B, G)
    out["progress"] = (end - start).clamp_min(0.0)
    out["comfort"] = comfort_v1(st["ax"], st["ay"], st["heading"])
    out["lk"] = lane_keeping(ctx, geo, flags, fast)
    out["hc"] = history_comfort(ctx, st)
    out["ec"] = extended_comfort(st, previous_states)
    if keep_states:
        out["states"] = st
    return out


def _chunked_raw(ctx: ScoringContext, traj: torch.Tensor, previous_states, keep_states: bool,
                 fast: bool = False, sim_dtype: torch.dtype | None = None, reference: bool = False) -> dict[str, Any]:
    b, g = traj.shape[:2]
    step = max(1, (FAST["chunk"] if fast else CANDIDATE_CHUNK) // b)
    sim_dtype = sim_dtype or (FAST["sim_dtype"] if fast else torch.float64)
    parts = []
    for j in range(0, g, step):
        prev = None
        if previous_states is not None:
            prev = {k: (v if v.shape[1] == 1 else v[:, j:j + step]) for k, v in previous_states.items() if torch.is_tensor(v)}
        parts.append(raw_metrics(ctx, traj[:, j:j + step], prev, keep_states, sim_dtype, reference, fast))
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


def aggregate(raw: dict[str, torch.Tensor], reference: torch.Tensor | None, human: dict[str, torch.Tensor] | None,
              ep_mode: str = "reference") -> dict[str, torch.Tensor]:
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
    pdms = mult1 * (PROGRESS_WEIGHT * ep + TTC_WEIGHT * raw["ttc"] + COMFORT_WEIGHT * raw["comfort"]) / (
        PROGRESS_WEIGHT + TTC_WEIGHT + COMFORT_WEIGHT)
    tlc = torch.ones_like(p)
    wsum = PROGRESS_WEIGHT + TTC_WEIGHT + LANE_KEEPING_WEIGHT + HISTORY_COMFORT_WEIGHT + EXTENDED_COMFORT_WEIGHT

    def epdms_of(m: dict[str, torch.Tensor]) -> torch.Tensor:
        return m["nc"] * m["dac"] * m["ddc"] * tlc * (
            PROGRESS_WEIGHT * ep2 + TTC_WEIGHT * m["ttc_v2"] + LANE_KEEPING_WEIGHT * m["lk"]
            + HISTORY_COMFORT_WEIGHT * raw["hc"] + EXTENDED_COMFORT_WEIGHT * raw["ec"]) / wsum

    star = epdms_of(raw)
    if human is not None:
        filt = {k: torch.where(human[k] == 0, torch.ones_like(raw[k]), raw[k]) for k in ("nc", "dac", "ddc", "ttc_v2", "lk")}
        epdms = epdms_of(filt)
    else:
        epdms = star
    return {"ep": ep, "ep_v2": ep2, "pdms": pdms, "tlc": tlc, "epdms": epdms, "epdms_star": star}


def previous_frame_states(previous_scenes: ScoringContext | Sequence[Scene] | Any, previous_trajectories) -> dict[str, torch.Tensor]:
    """Simulated states of the previous frame's plans (for EC): ``previous_scenes`` are the
    scenes 0.5 s earlier (same order), ``previous_trajectories (B, G or 1, T, 3)`` the plans made
    there, in their own ego frame. Returns a dict of ``(B, G or 1, S)`` tensors."""
    ctx = previous_scenes if isinstance(previous_scenes, ScoringContext) else ScoringContext.from_scenes(previous_scenes)
    return simulate_candidates(ctx, _as_trajectories(previous_trajectories, len(ctx)))


def score(scenes: ScoringContext | Sequence[Scene] | Any, trajectories, *, previous_states: dict | None = None,
          previous_plan: tuple | None = None, reference_progress=None, ep_mode: str = "reference",
          human_filter: bool = True, return_states: bool = False, fast: bool = False,
          sim_dtype: torch.dtype | None = None, reference: bool = False) -> PDMSResult:
    """Score ``trajectories (B, G, T, 3)`` (centre poses, ego frame) on ``B`` scenes.

    ``scenes``: a :class:`ScoringContext` (fastest when reused), a list of scenes, or a
    ``SceneBatch``. ``reference_progress (B,)`` overrides the scenes' cached EP reference
    (required when a scene's is NaN, unless ``ep_mode="group"``). ``previous_states``: the
    previous frame's simulated states for EC (see :func:`extended_comfort`); or pass
    ``previous_plan=(previous_scenes, previous_trajectories)`` and they are simulated here
    (:func:`previous_frame_states`). Without either, EC is 1. ``human_filter``:
    NAVSIM v2.2's filter for EPDMS. ``fast``: the :data:`FAST` settings (same sub-metrics;
    ``bench/scorer.py`` compares). ``sim_dtype`` overrides the simulation precision (experiments).
    ``reference``: the step-by-step float64 reference path (same sub-metrics, slower; see :data:`FAST`).
    Runs on the context's device (``ScoringContext.from_scenes(..., device="cuda")``).
    Returns a :class:`PDMSResult` of ``(B, G)`` tensors.
    """
    ctx = scenes if isinstance(scenes, ScoringContext) else ScoringContext.from_scenes(scenes)
    traj = _as_trajectories(trajectories, len(ctx)).to(ctx.length.device)
    ref = None
    if ep_mode == "reference":
        ref = ctx.reference_progress if reference_progress is None else torch.as_tensor(
            reference_progress, dtype=torch.float64, device=ctx.length.device)
        if ref.shape != (len(ctx),):
            raise ValueError(f"score: reference_progress has shape {tuple(ref.shape)}, expected ({len(ctx)},)")
        if not torch.isfinite(ref).all():
            bad = [ctx.scenes[i].scene_id for i in torch.nonzero(~torch.isfinite(ref))[:, 0].tolist()[:3]]
            raise ValueError(f"score: reference_progress is NaN for scene(s) {bad}; run "
                             "coworld_rl.rewards.metric_cache(scenes) first or pass reference_progress=")
    if previous_plan is not None:
        if previous_states is not None:
            raise ValueError("score: pass previous_states or previous_plan, not both")
        previous_states = previous_frame_states(*previous_plan)
    raw = _chunked_raw(ctx, traj, previous_states, return_states, fast, sim_dtype, reference)
    human_filter = human_filter and not ctx.extras.get("no_expert", False)  # from_arrays without an expert plan
    agg = aggregate(raw, ref, _human_metrics(ctx) if human_filter else None, ep_mode)
    vals = {k: raw[k] for k in ("nc", "dac", "ddc", "ttc", "comfort", "lk", "hc", "ec", "progress", "ttc_v2")}
    vals.update(agg)
    return PDMSResult(**vals, states=raw.get("states"))
