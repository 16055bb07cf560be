"""Comfort sub-metrics on the simulated states (pdms_report §4.7-4.9): v1 comfort, v2 history
comfort (HC) and two-frame extended comfort (EC), as Savitzky-Golay checks on ``(..., n)`` signals."""

from __future__ import annotations

import math

import torch

from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.savgol import savgol, savgol_many
from coworld_rl.types import DT_SIM as DT

# comfort bounds (pdm_comfort_metrics.py)
LON_ACC = (-4.05, 2.40)
LAT_ACC = 4.89
JERK = 8.37
LON_JERK = 4.13
YAW_ACC = 1.93
YAW_RATE = 0.95
EC_LIMITS = {"acc": 0.7, "jerk": 0.5, "yaw_rate": 0.1, "yaw_acc": 0.1}


def phase_unwrap(h: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """NAVSIM ``_phase_unwrap`` along ``dim``: ``h - 2 pi cumsum(round(diff(h) / 2 pi))``; ``h``
    itself where no step jumps (``h - 2 pi 0 == h``)."""
    jumps = torch.round(torch.diff(h, dim=dim) / (2 * math.pi))
    if not bool(jumps.any()):
        return h
    return h - 2 * math.pi * torch.cat([torch.zeros_like(h.narrow(dim, 0, 1)), torch.cumsum(jumps, dim)], dim)


def hypot_head(x: torch.Tensor, y: torch.Tensor, k: int) -> torch.Tensor:
    """``torch.hypot(x, y)`` for ``y`` that is zero past its first ``k`` entries along the last
    axis (the simulated ``vy``, ``ay``: only the initial state's is non-zero), checked: ``|x|``
    there, since ``hypot(x, +-0) == |x|`` exactly, and hypot only on the head (hypot costs ~15
    abs on CPU). Any other ``y`` gets the plain hypot; the values are the same either way."""
    if y.shape[-1] <= k or bool(y[..., k:].any()):
        return torch.hypot(x, y)
    out = x.abs()
    if k:  # contiguous operands: torch's strided hypot is a scalar loop that can differ by an ulp
        out[..., :k] = torch.hypot(x[..., :k].contiguous(), y[..., :k].contiguous())
    return out


def shared_rows(x: torch.Tensor) -> torch.Tensor:
    """``x (..., G, n)`` -> ``x[..., :1, :]`` when every candidate's signal equals the first one's
    (checked; the simulated ``ay`` is the scene's initial value then zeros), else ``x``: a filter
    along the last axis then runs once per scene, and its ``(..., 1)`` verdict broadcasts."""
    if x.dim() >= 2 and x.shape[-2] > 1 and bool((x == x[..., :1, :]).all()):
        return x[..., :1, :]
    return x


def _within(x: torch.Tensor, lo: float, hi: float, dim: int = -1) -> torch.Tensor:
    """``((x > lo) & (x < hi)).all(dim)`` through the extremes (the same values, NaN included:
    it fails every comparison and the reductions propagate it): two reductions instead of four
    full-size ops, one for a symmetric range (``|x| < hi``). ``amin`` and ``amax`` apart cost
    half of one ``aminmax`` on CPU."""
    if lo == -hi:
        return x.abs().amax(dim) < hi
    return (x.amin(dim) > lo) & (x.amax(dim) < hi)


def comfort_v1(ax: torch.Tensor, ay: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """v1 comfort (§4.7) on ``(..., n)`` signals -> ``(...)`` float64 in {0, 1}."""
    n = ax.shape[-1]
    lon = savgol(ax, n, 2)
    lat = savgol(shared_rows(ay), n, 2)
    jerk = savgol(savgol(hypot_head(ax, ay, 1), 8, 2), n, 2, deriv=1, delta=DT)
    lon_jerk = savgol(savgol(ax, 8, 2), n, 2, deriv=1, delta=DT)
    # window 5: NAVSIM drops the caller's window
    yaw_acc, yaw_rate = savgol_many(phase_unwrap(heading), (5, 3, 2, DT), (5, 2, 1, DT))
    ok = (
        _within(lon, *LON_ACC)
        & _within(lat, -LAT_ACC, LAT_ACC)
        & _within(jerk, -JERK, JERK)
        & _within(lon_jerk, -LON_JERK, LON_JERK)
        & _within(yaw_acc, -YAW_ACC, YAW_ACC)
        & _within(yaw_rate, -YAW_RATE, YAW_RATE)
    )
    return ok.to(torch.float64)


def comfort_v2(ax, ay, heading, yaw_rate, yaw_acc, rear_to_centre, ay_head: int = 0) -> torch.Tensor:
    """v2 comfort (history comfort's check, §4.8) on ``(..., n)`` signals -> ``(...)`` in {0, 1}.
    Longitudinal acceleration is NAVSIM's "centre" value ``ax + d w^2 + d alpha`` (its sign
    convention, kept), lateral is ``ay``; windows 8 / 15 / 5. ``ay_head``: entries of ``ay`` that
    may be non-zero (:func:`hypot_head`; checked)."""
    d = rear_to_centre[..., None]
    ax_c = ax + d * yaw_rate**2 + d * yaw_acc
    lon = savgol(ax_c, 8, 2)
    lat = savgol(shared_rows(ay), 8, 2)
    jerk = savgol(savgol(hypot_head(ax, ay, ay_head), 8, 2), 15, 2, deriv=1, delta=DT)
    lon_jerk = savgol(lon, 15, 2, deriv=1, delta=DT)  # lon is savgol(ax_c, 8, 2)
    y_acc, y_rate = savgol_many(phase_unwrap(heading), (5, 3, 2, DT), (5, 2, 1, DT))
    ok = (
        _within(lon, *LON_ACC)
        & _within(lat, -LAT_ACC, LAT_ACC)
        & _within(jerk, -JERK, JERK)
        & _within(lon_jerk, -LON_JERK, LON_JERK)
        & _within(y_acc, -YAW_ACC, YAW_ACC)
        & _within(y_rate, -YAW_RATE, YAW_RATE)
    )
    return ok.to(torch.float64)


def history_comfort(ctx: ScoringContext, st: dict[str, torch.Tensor]) -> torch.Tensor:
    """HC (§4.8): v2 comfort over the 14 past states + the 41 simulated states, ``(B, G)``."""
    b, g, _ = st["ax"].shape
    # ay once per scene where every candidate's is the same (the simulation's; shared_rows)
    sim = {k: shared_rows(st[k]) if k == "ay" else st[k] for k in ("heading", "ax", "ay", "yaw_rate", "yaw_acc")}
    cat = {k: torch.cat([ctx.past[k][:, None].expand(b, v.shape[1], -1), v], -1) for k, v in sim.items()}
    # the past headings live in the same (current ego) frame as the simulated ones
    return comfort_v2(
        cat["ax"],
        cat["ay"],
        cat["heading"],
        cat["yaw_rate"],
        cat["yaw_acc"],
        (ctx.length / 2)[:, None].expand(b, g),
        ay_head=ctx.past["ay"].shape[-1] + 1,
    )


def _ec_features(ax, ay, heading) -> dict[str, torch.Tensor]:
    acc = savgol(torch.hypot(ax, ay), 8, 2)
    yaw = phase_unwrap(heading)
    return {
        "acc": acc,
        "jerk": savgol(acc, 15, 2, deriv=1, delta=DT),
        "yaw_rate": savgol(yaw, 5, 2, deriv=1, delta=DT),
        "yaw_acc": savgol(yaw, 5, 2, deriv=2, delta=DT),
    }


def extended_comfort(
    st: dict[str, torch.Tensor], prev: dict[str, torch.Tensor] | None, overlap_shift: int = 5
) -> torch.Tensor:
    """EC (§4.9): RMS differences of acceleration, jerk, yaw rate and yaw acceleration between
    this frame's states ``[:-5]`` and the previous frame's ``[5:]`` (0.5 s earlier). ``prev``: dict
    with ``ax, ay, heading`` of shape ``(B, G or 1, S)`` (e.g. the previous frame's
    ``PDMSResult.states``); None gives 1. The four features do not change under a rigid change of
    frame, so the previous states may stay in the previous frame's ego frame."""
    b, g, s = st["heading"].shape  # (the fast path's states hold ax, ay only when prev is given)
    if prev is None:
        return torch.ones(b, g, dtype=torch.float64, device=st["heading"].device)
    for k in ("ax", "ay", "heading"):
        if k not in prev:
            raise ValueError(f"score: previous_states lacks key {k!r}")
        if prev[k].dim() != 3 or prev[k].shape[0] != b or prev[k].shape[1] not in (1, g) or prev[k].shape[2] != s:
            raise ValueError(
                f"score: previous_states[{k!r}] has shape {tuple(prev[k].shape)}, expected ({b}, {g} or 1, {s})"
            )
    cur = _ec_features(
        st["ax"][..., :-overlap_shift], st["ay"][..., :-overlap_shift], st["heading"][..., :-overlap_shift]
    )
    p = {
        k: torch.as_tensor(prev[k], dtype=torch.float64, device=st["ax"].device)[..., overlap_shift:].expand(b, g, -1)
        for k in ("ax", "ay", "heading")
    }
    old = _ec_features(p["ax"], p["ay"], p["heading"])
    ok = torch.ones(b, g, dtype=torch.bool, device=st["ax"].device)
    for k, limit in EC_LIMITS.items():
        ok &= torch.sqrt(((cur[k] - old[k]) ** 2).mean(-1)) <= limit
    return ok.to(torch.float64)
