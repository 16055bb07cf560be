"""Time-major v1 comfort and history comfort for the fast scorer path (:func:`comfort_v1` and
:func:`history_comfort` of :mod:`~coworld_rl.rewards.comfort` on the simulation's ``(S, M)`` rows).

The same checks in the same arithmetic, laid out time-major: each Savitzky-Golay filter is
``round(F @ y)`` with ``y (n, M)`` (MKL's product is ~20 % faster that way round than ``y @ F.T``),
the bound checks reduce over rows (vectorised along the candidates; a 41- or 55-wide reduction
along the last axis costs ~5-10x), the past states of HC are stacked on top of the simulated rows,
and no candidate-major copies of ``ax``, ``yaw_rate``, ``yaw_acc`` are made. The simulation's
``ay`` is its initial value then zeros, so the lateral checks run once per scene when every
candidate of the scene starts with the same ``ay`` (checked) and ``hypot(ax, ay)`` is ``|ax|``
past the initial state (exactly). Values equal the candidate-major functions' up to the order of
MKL's sums before the 8-decimal rounding (tests and ``bench/scorer.py --check-reference`` compare).
"""

from __future__ import annotations

import torch

from coworld_rl.rewards.comfort import JERK, LAT_ACC, LON_ACC, LON_JERK, YAW_ACC, YAW_RATE, _within, phase_unwrap
from coworld_rl.rewards.context import ScoringContext
from coworld_rl.rewards.savgol import savgol_matrix
from coworld_rl.types import DT_SIM as DT


def savgol_rows(y: torch.Tensor, window: int, poly: int, deriv: int = 0, delta: float = 1.0) -> torch.Tensor:
    """:func:`~coworld_rl.rewards.savgol.savgol` along the first axis of ``y (n, M)``."""
    return torch.round(savgol_matrix(y.shape[0], window, poly, deriv, delta, y.dtype, y.device) @ y, decimals=8)


def _savgol_many_rows(y: torch.Tensor, *specs: tuple) -> tuple[torch.Tensor, ...]:
    n = y.shape[0]
    m = torch.cat([savgol_matrix(n, *spec, dtype=y.dtype, device=y.device) for spec in specs], 0)  # (k n, n)
    return tuple(torch.round(m @ y, decimals=8).split(n, 0))


def _yaw_ok(heading: torch.Tensor) -> torch.Tensor:
    yaw_acc, yaw_rate = _savgol_many_rows(phase_unwrap(heading, dim=0), (5, 3, 2, DT), (5, 2, 1, DT))
    return _within(yaw_acc, -YAW_ACC, YAW_ACC, dim=0) & _within(yaw_rate, -YAW_RATE, YAW_RATE, dim=0)


def _lateral_ok(ay_head: torch.Tensor, n: int, window: int, b: int) -> torch.Tensor:
    """The lateral-acceleration check of signals ``[ay_head, 0, ..., 0]`` (length ``n``; ``ay_head
    (k, M)``) -> ``(B, 1)`` when every candidate of a scene has the same head, else ``(B, G)``."""
    k, m = ay_head.shape
    per = ay_head.view(k, b, m // b)
    if bool((per == per[..., :1]).all()):
        ay_head = per[..., 0]  # (k, B): once per scene
    y = torch.zeros(n, ay_head.shape[1], dtype=ay_head.dtype, device=ay_head.device)
    y[:k] = ay_head
    return _within(savgol_rows(y, window, 2), -LAT_ACC, LAT_ACC, dim=0).view(b, -1)


def _hypot_head_rows(x: torch.Tensor, y_head: torch.Tensor) -> torch.Tensor:
    """``hypot(x, y)`` for ``y`` whose rows past ``y_head (k, M)`` are zero: ``|x|`` there (exact)."""
    out = x.abs()
    k = y_head.shape[0]
    out[:k] = torch.hypot(x[:k], y_head.contiguous())  # contiguous rows: torch's vectorised hypot
    return out


def comfort_v1_rows(rows: dict[str, torch.Tensor], b: int) -> torch.Tensor:
    """:func:`~coworld_rl.rewards.comfort.comfort_v1` on the simulation's time-major rows (``ax,
    heading (S, M)``, ``ay0 (M,)``; :func:`~coworld_rl.rewards.simulate.simulate_rows`'s
    ``rows_out``) -> ``(B, G)`` float64."""
    ax, heading = rows["ax"].to(torch.float64), rows["heading"].to(torch.float64)
    ay0 = rows["ay0"].to(torch.float64)[None]
    n = ax.shape[0]
    ok = _within(savgol_rows(ax, n, 2), *LON_ACC, dim=0)
    ok &= _within(
        savgol_rows(savgol_rows(_hypot_head_rows(ax, ay0), 8, 2), n, 2, deriv=1, delta=DT), -JERK, JERK, dim=0
    )
    ok &= _within(savgol_rows(savgol_rows(ax, 8, 2), n, 2, deriv=1, delta=DT), -LON_JERK, LON_JERK, dim=0)
    ok &= _yaw_ok(heading)
    return (ok.view(b, -1) & _lateral_ok(ay0, n, n, b)).to(torch.float64)


def _with_past(past: torch.Tensor, sim: torch.Tensor, b: int) -> torch.Tensor:
    """``past (B, P)`` per scene on top of ``sim (S, M)`` rows -> ``(P + S, M)``."""
    p, (s, m) = past.shape[1], sim.shape
    out = torch.empty(p + s, m, dtype=sim.dtype, device=sim.device)
    out[:p].view(p, b, m // b).copy_(past.T[..., None])
    out[p:] = sim
    return out


def history_comfort_rows(ctx: ScoringContext, rows: dict[str, torch.Tensor], b: int) -> torch.Tensor:
    """:func:`~coworld_rl.rewards.comfort.history_comfort` (v2 comfort over the 14 past states and
    the 41 simulated ones) on the simulation's time-major rows -> ``(B, G)`` float64."""
    sim = {k: rows[k].to(torch.float64) for k in ("ax", "heading", "yaw_rate", "yaw_acc")}
    m = sim["ax"].shape[1]
    ax, heading, yaw_rate, yaw_acc = (
        _with_past(ctx.past[k], sim[k], b) for k in ("ax", "heading", "yaw_rate", "yaw_acc")
    )
    n, p = ax.shape[0], ctx.past["ay"].shape[1]
    ay_head = torch.cat(
        [ctx.past["ay"].T[..., None].expand(p, b, m // b).reshape(p, m), rows["ay0"].to(torch.float64)[None]]
    )
    d = (ctx.length / 2)[:, None].expand(b, m // b).reshape(1, m)  # rear axle -> centre
    ax_c = ax + d * yaw_rate**2 + d * yaw_acc  # comfort_v2's centre value
    lon = savgol_rows(ax_c, 8, 2)
    ok = _within(lon, *LON_ACC, dim=0)
    ok &= _within(
        savgol_rows(savgol_rows(_hypot_head_rows(ax, ay_head), 8, 2), 15, 2, deriv=1, delta=DT), -JERK, JERK, dim=0
    )
    ok &= _within(savgol_rows(lon, 15, 2, deriv=1, delta=DT), -LON_JERK, LON_JERK, dim=0)
    ok &= _yaw_ok(heading)
    return (ok.view(b, -1) & _lateral_ok(ay_head, n, 8, b)).to(torch.float64)
