"""Reference planners: log replay, constant velocity and a PDM-Closed-style rule planner.

Each has ``plan(batch) -> (B, T, 3)`` float32 centre poses in the ego frame (``batch`` is a
``SceneBatch``, a list of scenes or a :class:`ScoringContext`), deterministic.

Log replay (the expert's future) and PDM-Closed (scores its proposals against the logged agents
over 0-4 s) are *privileged* (``privileged = True``): they read the whole Scene, so ``eval`` hands
them Scenes and marks their rows; constant velocity needs only the Observation (the t0 velocity).

PDM-Closed-style (NAVSIM's metric-cache planner, pdms_report §4.5): 15 proposals = IDM along the
centreline at 5 target-speed fractions (0.2 ... 1.0) x 3 lateral offsets (0, -1, +1 m). The IDM
leader is the nearest agent ahead inside the proposal's corridor, agents forecast by constant
velocity from their current state (as PDM-Closed does). Proposals are tracked and scored by the
same scorer (EP normalised over the 15 proposals, as in PDM-Closed's internal scorer) and the best
PDMS wins.

* Target-speed reference: ``max(start-lane speed limit, current ego speed)`` (15 m/s fallback when
  a scene has no limit). highway-env's merge lanes keep a 20 m/s limit while traffic drives about
  30 m/s, so a limit-only reference makes the planner crawl there and the EP reference too weak.
* Tie-break: proposals within :data:`TIE_TOLERANCE` PDMS of the best count as tied (otherwise the
  argmax is decided by millimetres of progress between offsets); among those the centreline
  (offset 0) wins, then -1 m, then +1 m, and within one offset the higher PDMS, then the faster
  fraction.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.scorer import score
from coworld_rl.types import DT_PLAN, DT_SIM, S_STATES, T_PLAN

SPEED_FRACTIONS = (1.0, 0.8, 0.6, 0.4, 0.2)
"""Target-speed fractions (NAVSIM's 0.2 ... 1.0; listed fastest first for the tie-break)."""
LATERAL_OFFSETS = (0.0, -1.0, 1.0)
"""Metres, along the centreline normal (+ = driver's right); listed in tie-break order."""
FALLBACK_TARGET_VELOCITY = 15.0
MIN_GAP = 1.0
HEADWAY = 1.5
ACCEL_MAX = 1.5
DECEL_MAX = 3.0
TIE_TOLERANCE = 1e-3


def as_context(batch: Any) -> ScoringContext:
    """A :class:`ScoringContext` for a SceneBatch / scene list / context."""
    return batch if isinstance(batch, ScoringContext) else ScoringContext.from_scenes(getattr(batch, "scenes", batch))


class LogReplayPlanner:
    """The expert's logged future (the ground truth)."""

    name = "log-replay"
    privileged = True
    """Reads the expert's future."""

    def plan(self, batch: Any) -> torch.Tensor:
        scenes = batch.scenes if hasattr(batch, "scenes") else batch
        return torch.as_tensor(np.stack([s.future for s in scenes]), dtype=torch.float32)


class ConstantVelocityPlanner:
    """NAVSIM's constant-velocity agent: the current speed straight along the current heading."""

    name = "constant-velocity"
    privileged = False
    """Reads the t0 velocity only: works on Observations."""

    def plan(self, batch: Any) -> torch.Tensor:
        scenes = batch.scenes if hasattr(batch, "scenes") else batch
        speed = torch.tensor([float(np.hypot(*s.velocity)) for s in scenes], dtype=torch.float32)
        t = torch.arange(1, T_PLAN + 1, dtype=torch.float32) * DT_PLAN
        out = torch.zeros(len(scenes), T_PLAN, 3)
        out[..., 0] = speed[:, None] * t
        return out


# ----------------------------------------------------------------------------------- centreline
def project(ctx: ScoringContext, px: torch.Tensor, py: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Arclength and signed lateral offset (+ = right of the direction of travel) of points
    ``(B, Q)`` on each scene's centreline (nearest segment, extrapolated past the ends)."""
    cl = ctx.centerline
    sx, sy = cl["start"][:, None, :, 0], cl["start"][:, None, :, 1]
    ux, uy = cl["direction"][:, None, :, 0], cl["direction"][:, None, :, 1]
    ln = cl["length"][:, None]
    rx, ry = px[..., None] - sx, py[..., None] - sy
    s = rx * ux + ry * uy
    sc = torch.minimum(s.clamp_min(0.0), ln)
    d2 = (rx - sc * ux) ** 2 + (ry - sc * uy) ** 2
    valid = cl["radius0"][:, None] > 0
    d2 = torch.where(valid, d2, torch.full_like(d2, float("inf")))
    j = d2.argmin(-1, keepdim=True)
    n_valid = valid[:, 0].sum(-1)  # (B,)
    first = j[..., 0] == 0
    last = j[..., 0] == (n_valid - 1)[:, None]
    s_j = s.gather(-1, j)[..., 0]
    ln_j = ln.expand_as(s).gather(-1, j)[..., 0]
    s_use = torch.where(first & (s_j < 0), s_j, torch.where(last & (s_j > ln_j), s_j, s_j.clamp(min=0.0).minimum(ln_j)))
    arclen = cl["cumlen"][:, None].expand_as(s).gather(-1, j)[..., 0] + s_use
    lateral = (-rx * uy + ry * ux).gather(-1, j)[..., 0]
    return arclen, lateral


def centreline_pose(ctx: ScoringContext, arclen: torch.Tensor, offset: torch.Tensor) -> torch.Tensor:
    """Poses ``(B, Q, 3)`` at arclength ``(B, Q)`` on the centreline, shifted ``offset (B, Q)``
    along the normal; heading = segment direction; linear extrapolation past either end."""
    cl = ctx.centerline
    valid = cl["radius0"] > 0
    big = torch.finfo(torch.float64).max
    cum = torch.where(valid, cl["cumlen"], torch.full_like(cl["cumlen"], big))
    j = (torch.searchsorted(cum.contiguous(), arclen.contiguous(), right=True) - 1).clamp_min(0)
    n_valid = valid.sum(-1, keepdim=True)
    j = torch.minimum(j, n_valid - 1)
    start = cl["start"].gather(1, j[..., None].expand(*j.shape, 2))
    u = cl["direction"].gather(1, j[..., None].expand(*j.shape, 2))
    ds = arclen - cl["cumlen"].gather(1, j)
    x = start[..., 0] + ds * u[..., 0] - offset * u[..., 1]
    y = start[..., 1] + ds * u[..., 1] + offset * u[..., 0]
    return torch.stack([x, y, torch.atan2(u[..., 1], u[..., 0])], -1)


# ----------------------------------------------------------------------------------- IDM
def idm_proposals(ctx: ScoringContext) -> torch.Tensor:
    """``(B, P, T, 3)`` proposals, P = len(LATERAL_OFFSETS) * len(SPEED_FRACTIONS), offset-major."""
    b = len(ctx)
    dev = ctx.length.device
    f64 = torch.float64
    frac = torch.tensor(SPEED_FRACTIONS, dtype=f64, device=dev)
    offs = torch.tensor(LATERAL_OFFSETS, dtype=f64, device=dev)
    p = len(offs) * len(frac)
    off_p = offs.repeat_interleave(len(frac))[None].expand(b, p)  # (B, P)
    limit = torch.where(
        ctx.speed_limit > 0, ctx.speed_limit, torch.full_like(ctx.speed_limit, FALLBACK_TARGET_VELOCITY)
    )
    v_target = (torch.maximum(limit, ctx.v0)[:, None] * frac.repeat(len(offs))[None]).clamp_min(0.1)
    zero = torch.zeros(b, 1, dtype=f64, device=dev)
    s0, _ = project(ctx, zero, zero)
    s = s0.expand(b, p).clone()
    v = ctx.v0.clamp_min(0.0)[:, None].expand(b, p).clone()
    # agents: constant velocity from frame 0, projected on the centreline at every step
    a0 = ctx.agents[:, 0]  # (B, N, 5)
    vel0 = ctx.agents_velocity[:, 0]  # (B, N, 2)
    alive = ctx.agents_valid[:, 0]  # (B, N)
    n = a0.shape[1]
    half_len = (ctx.length[:, None] + a0[..., 3]) / 2  # (B, N)
    half_wid = (ctx.width[:, None] + a0[..., 4]) / 2
    samples = []
    for step in range(1, S_STATES):
        t = (step - 1) * DT_SIM
        ax, ay = a0[..., 0] + vel0[..., 0] * t, a0[..., 1] + vel0[..., 1] * t
        sa, la = project(ctx, ax, ay)  # (B, N)
        # agent speed along the path: velocity on the local centreline direction
        pose = centreline_pose(ctx, sa, torch.zeros_like(sa))
        v_lead = vel0[..., 0] * torch.cos(pose[..., 2]) + vel0[..., 1] * torch.sin(pose[..., 2])
        gap = sa[:, None] - s[..., None] - half_len[:, None]  # (B, P, N)
        in_lane = ((la[:, None] - off_p[..., None]).abs() < half_wid[:, None]) & alive[:, None]
        ahead = in_lane & (sa[:, None] > s[..., None])
        gap = torch.where(ahead, gap, torch.full_like(gap, float("inf")))
        lead_gap, lead = gap.min(-1)
        lead_v = v_lead[:, None].expand(b, p, n).gather(-1, lead[..., None])[..., 0]
        free = 1 - (v / v_target) ** 4
        s_star = MIN_GAP + (v * HEADWAY + v * (v - lead_v) / (2 * (ACCEL_MAX * DECEL_MAX) ** 0.5)).clamp_min(0.0)
        inter = torch.where(torch.isfinite(lead_gap), (s_star / lead_gap.clamp_min(1e-3)) ** 2, torch.zeros_like(v))
        acc = (ACCEL_MAX * (free - inter)).clamp(-DECEL_MAX, ACCEL_MAX)
        v_new = (v + acc * DT_SIM).clamp_min(0.0)
        s = s + 0.5 * (v + v_new) * DT_SIM
        v = v_new
        if step % round(DT_PLAN / DT_SIM) == 0:
            samples.append(s.clone())
    arc = torch.stack(samples, -1)  # (B, P, T)
    poses = centreline_pose(ctx, arc.reshape(b, -1), off_p[..., None].expand(b, p, T_PLAN).reshape(b, -1))
    return poses.reshape(b, p, T_PLAN, 3)


def pdm_closed(ctx: ScoringContext) -> dict[str, torch.Tensor]:
    """Run the PDM-Closed-style planner: ``plan (B, T, 3)``, ``index (B,)`` chosen proposal,
    ``reference_progress (B,)`` = its raw progress x NC x DAC, ``pdms (B, P)`` of all proposals."""
    props = idm_proposals(ctx)
    res = score(ctx, props, ep_mode="group", human_filter=False)
    pdms = res["pdms"]
    b, p = pdms.shape
    n_frac = len(SPEED_FRACTIONS)
    rank = torch.arange(p, device=pdms.device) // n_frac  # offset rank, 0 = centreline
    order = torch.arange(p, device=pdms.device) % n_frac  # fastest first
    tied = pdms >= pdms.amax(1, keepdim=True) - TIE_TOLERANCE
    key = tied * 1e6 - rank[None] * 1e3 + pdms - order[None] * 1e-9
    idx = key.argmax(1)
    bi = torch.arange(b, device=pdms.device)
    ref = (res["progress"] * res["nc"] * res["dac"])[bi, idx]
    return {"plan": props[bi, idx], "index": idx, "reference_progress": ref, "pdms": pdms, "proposals": props}


def with_pdm_reference(ctx: ScoringContext) -> ScoringContext:
    """A copy of ``ctx`` whose ``reference_progress`` is the PDM-Closed-style planner's (what
    :func:`~coworld_rl.rewards.metric_cache` stores for scenes): EP's reference for a context built
    from arrays (:func:`~coworld_rl.rewards.standalone.context_from_arrays`)."""
    return ctx.with_reference_progress(pdm_closed(ctx)["reference_progress"])


class PDMClosedPlanner:
    """PDM-Closed-style rule planner (see module doc)."""

    name = "pdm-closed"
    privileged = True
    """Scores its proposals against the logged agents (their future), as NAVSIM's PDM-Closed does."""

    def plan(self, batch: Any) -> torch.Tensor:
        return pdm_closed(as_context(batch))["plan"].to(torch.float32)


REFERENCE_PLANNERS = {
    "log-replay": LogReplayPlanner,
    "constant-velocity": ConstantVelocityPlanner,
    "pdm-closed": PDMClosedPlanner,
}
"""Planner name -> class, for ``coworld-rl eval --planner``."""
