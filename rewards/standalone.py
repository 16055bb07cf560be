"""The scorer without the rest of the library: a :class:`ScoringContext` from plain arrays.

:func:`context_from_arrays` (exported as ``coworld_rl.rewards.context_from_arrays``) takes batched numpy / torch
arrays in the ego frame of each scene (origin at the ego centre, +x along its heading) and
returns the same context :meth:`ScoringContext.from_scenes` builds from :class:`Scene` records
(the example is in the :mod:`coworld_rl.rewards` docstring).

Lanes are centrelines with widths (a lane's area is the capsule of half its width around the
polyline, see :mod:`~coworld_rl.rewards.geometry`); polygons are not accepted. Without
``lane_on_centerline`` the centreline is chained from the start lane through the route lanes
(:func:`~coworld_rl.rewards.centerline.chain_lanes`). Without ``expert`` NAVSIM v2's human
filter is off (``epdms == epdms_star``). Without ``reference_progress`` EP needs
:func:`~coworld_rl.rewards.planners.with_pdm_reference` (the PDM-Closed-style planner) or
``score(..., reference_progress=...)``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from coworld_rl.rewards.context import ScoringContext
from coworld_rl.types import DT_SIM, H_HIST, S_STATES, T_PLAN


@dataclass
class SceneArrays:
    """One scene's scorer inputs (the attributes of :class:`~coworld_rl.types.Scene` the scorer
    reads), numpy, ego frame. Shapes: ``lanes (L, P, 2)``, ``lanes_valid, lane_widths (L, P)``,
    ``lane_on_route, lane_on_centerline, lane_in_junction, lane_speed_limit (L,)``, ``ego_size,
    velocity, acceleration (2,)``, ``history (H, 3)``, ``agents (S, N, 5)``, ``agents_valid (S, N)``,
    ``agents_velocity (S, N, 2)``, ``future (T, 3)`` (the expert plan for the human filter)."""

    scene_id: str
    lanes: np.ndarray
    lanes_valid: np.ndarray
    lane_widths: np.ndarray
    lane_on_route: np.ndarray
    lane_on_centerline: np.ndarray
    lane_in_junction: np.ndarray
    lane_speed_limit: np.ndarray
    ego_size: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    steering: float
    yaw_rate: float
    history: np.ndarray
    agents: np.ndarray
    agents_valid: np.ndarray
    agents_velocity: np.ndarray
    future: np.ndarray
    reference_progress: float = float("nan")
    scenario: str = "custom"
    variant: str = ""


def _arr(name: str, value: Any, shape: tuple, dtype=np.float64) -> np.ndarray:
    """``value`` as a numpy array broadcast to ``shape``; one-line errors naming the argument."""
    if hasattr(value, "detach"):
        value = value.detach().cpu().numpy()
    a = np.asarray(value)
    if dtype is bool:
        a = a.astype(bool)
    else:
        if not np.issubdtype(a.dtype, np.number) and a.dtype != bool:
            raise ValueError(f"from_arrays: {name} must be numeric, got dtype {a.dtype}")
        a = a.astype(dtype)
        if not np.isfinite(a).all():
            bad = np.argwhere(~np.isfinite(a))[0].tolist()
            raise ValueError(f"from_arrays: {name} holds NaN/inf (first at index {bad})")
    try:
        return np.broadcast_to(a, shape).copy()
    except ValueError:
        raise ValueError(
            f"from_arrays: {name} has shape {a.shape}, expected {shape} (or broadcastable to it)"
        ) from None


def scene_arrays(
    *,
    lanes,
    lane_widths=4.0,
    lanes_valid=None,
    lane_on_route=None,
    lane_on_centerline=None,
    lane_in_junction=None,
    lane_speed_limit=None,
    speed=None,
    velocity=None,
    acceleration=None,
    steering=None,
    yaw_rate=None,
    ego_size=(5.0, 2.0),
    history=None,
    agents=None,
    agents_valid=None,
    agents_velocity=None,
    expert=None,
    reference_progress=None,
    scene_ids=None,
) -> tuple[list[SceneArrays], bool]:
    """Validate batched arrays (see :func:`context_from_arrays`) into ``B`` :class:`SceneArrays`;
    also returns whether an expert plan was given."""
    lanes = _arr("lanes", lanes, np.shape(lanes))
    if lanes.ndim != 4 or lanes.shape[-1] != 2:
        raise ValueError(f"from_arrays: lanes must have shape (B, L, P, 2), got {lanes.shape}")
    b, n_l, n_p = lanes.shape[:3]
    if n_l == 0 or n_p < 2:
        raise ValueError(f"from_arrays: lanes need L >= 1 lanes of P >= 2 points, got {lanes.shape}")
    valid = _arr("lanes_valid", True if lanes_valid is None else lanes_valid, (b, n_l, n_p), bool)
    widths = np.asarray(lane_widths.detach().cpu() if hasattr(lane_widths, "detach") else lane_widths, np.float64)
    if widths.ndim == 2:  # (B, L): one width per lane
        widths = widths[..., None]
    widths = _arr("lane_widths", widths, (b, n_l, n_p))
    if (widths[valid] <= 0).any():
        raise ValueError("from_arrays: lane_widths must be > 0")
    route = _arr("lane_on_route", True if lane_on_route is None else lane_on_route, (b, n_l), bool)
    centre = _arr("lane_on_centerline", False if lane_on_centerline is None else lane_on_centerline, (b, n_l), bool)
    junction = _arr("lane_in_junction", False if lane_in_junction is None else lane_in_junction, (b, n_l), bool)
    limit = _arr("lane_speed_limit", 0.0 if lane_speed_limit is None else lane_speed_limit, (b, n_l))
    if velocity is None:
        if speed is None:
            raise ValueError("from_arrays: pass speed (B,) or velocity (B, 2) of the ego")
        velocity = np.stack([_arr("speed", speed, (b,)), np.zeros(b)], -1)
    vel = _arr("velocity", velocity, (b, 2))
    acc = _arr("acceleration", 0.0 if acceleration is None else acceleration, (b, 2))
    steer = _arr("steering", 0.0 if steering is None else steering, (b,))
    yaw = _arr("yaw_rate", 0.0 if yaw_rate is None else yaw_rate, (b,))
    size = _arr("ego_size", ego_size, (b, 2))
    if (size <= 0).any():
        raise ValueError(f"from_arrays: ego_size must be > 0, got {size.tolist()}")
    if history is None:  # constant speed straight behind the ego
        t = (np.arange(H_HIST) - (H_HIST - 1)) * 0.5
        history = np.stack([vel[:, :1] * t, vel[:, 1:] * t, np.zeros((b, H_HIST))], -1)
    hist = _arr("history", history, (b, H_HIST, 3))
    if np.abs(hist[:, -1]).max() > 1e-3:
        raise ValueError("from_arrays: history must end at the ego origin (0, 0, 0)")
    if agents is None:
        agents = np.zeros((b, S_STATES, 0, 5))
    ag = np.asarray(agents.detach().cpu() if hasattr(agents, "detach") else agents, np.float64)
    if ag.ndim != 4 or ag.shape[0] != b or ag.shape[1] != S_STATES or ag.shape[3] != 5:
        raise ValueError(
            f"from_arrays: agents must have shape (B={b}, S={S_STATES}, N, 5) boxes (x, y, psi, length, "
            f"width) at 10 Hz over 0..4 s, got {ag.shape}"
        )
    n_a = ag.shape[2]
    ag_valid = _arr("agents_valid", True if agents_valid is None else agents_valid, (b, S_STATES, n_a), bool)
    ag = np.where(ag_valid[..., None], ag, 0.0)
    ag = _arr("agents", ag, ag.shape)
    if agents_velocity is None:  # finite differences of the centres: forward, else backward, else 0
        d = np.diff(ag[..., :2], axis=1) / DT_SIM
        ok = (ag_valid[:, 1:] & ag_valid[:, :-1])[..., None]
        fwd, bwd = np.zeros_like(ag[..., :2]), np.zeros_like(ag[..., :2])
        ok_f, ok_b = np.zeros_like(fwd, bool), np.zeros_like(fwd, bool)
        fwd[:, :-1], ok_f[:, :-1] = d, ok
        bwd[:, 1:], ok_b[:, 1:] = d, ok
        agents_velocity = np.where(ok_f, fwd, np.where(ok_b, bwd, 0.0))
    ag_vel = _arr("agents_velocity", agents_velocity, (b, S_STATES, n_a, 2))
    has_expert = expert is not None
    fut = _arr("expert", np.zeros((b, T_PLAN, 3)) if expert is None else expert, (b, T_PLAN, 3))
    ref = np.full(b, np.nan) if reference_progress is None else _arr("reference_progress", reference_progress, (b,))
    ids = [f"scene-{i}" for i in range(b)] if scene_ids is None else [str(s) for s in scene_ids]
    if len(ids) != b:
        raise ValueError(f"from_arrays: {len(ids)} scene_ids for B={b} scenes")
    out = [
        SceneArrays(
            ids[i],
            lanes[i],
            valid[i],
            widths[i],
            route[i],
            centre[i],
            junction[i],
            limit[i],
            size[i],
            vel[i],
            acc[i],
            float(steer[i]),
            float(yaw[i]),
            hist[i],
            ag[i],
            ag_valid[i],
            ag_vel[i],
            fut[i],
            float(ref[i]),
        )
        for i in range(b)
    ]
    for s in out:
        if not (s.lanes_valid.sum(-1) >= 2).any():
            raise ValueError(f"from_arrays: scene {s.scene_id!r} has no lane with 2 valid points")
    return out, has_expert


def context_from_arrays(device: str = "cpu", **arrays):
    """A :class:`~coworld_rl.rewards.context.ScoringContext` from batched arrays (ego frame):

    * ``lanes (B, L, P, 2)`` lane centrelines in driving direction; ``lane_widths`` scalar,
      ``(B, L)`` or ``(B, L, P)`` (default 4 m); ``lanes_valid (B, L, P)`` (default all);
      ``lane_on_route (B, L)`` (default all: DDC), ``lane_on_centerline (B, L)`` (default none:
      chained from the start lane), ``lane_in_junction (B, L)`` (default none),
      ``lane_speed_limit (B, L)`` m/s (default 0: PDM-Closed falls back to 15 m/s).
    * Ego: ``speed (B,)`` or ``velocity (B, 2)``; ``acceleration (B, 2)``, ``steering, yaw_rate
      (B,)`` (default 0); ``ego_size (2,)`` or ``(B, 2)`` length, width (default 5 x 2 m);
      ``history (B, 4, 3)`` poses at -1.5 .. 0 s (default: constant speed straight behind).
    * ``agents (B, 41, N, 5)`` boxes (x, y, psi, length, width) at 10 Hz over 0..4 s,
      ``agents_valid (B, 41, N)`` (default all), ``agents_velocity (B, 41, N, 2)`` (default: finite
      differences of the centres).
    * ``expert (B, 8, 3)``: the logged plan for NAVSIM v2's human filter (default none: filter off).
    * ``reference_progress (B,)`` m, EP's reference (default NaN); ``scene_ids`` (B strings).
    """
    scenes, has_expert = scene_arrays(**arrays)
    ctx = ScoringContext.from_scenes(scenes, device=device)
    ctx.extras["no_expert"] = not has_expert
    return ctx
