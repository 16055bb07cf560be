"""The scorer's LQR tracker and kinematic bicycle for ONE plan, in numpy float64 (the env's hot path).

:func:`coworld_rl.rewards.simulate.simulate` is batched torch: for a single candidate its ~3,000
tiny tensor ops cost ~70 ms of CPU, more than the traffic simulation of an env step. This module
runs the same equations on Python floats, reusing the scorer's constants, its precomputed
velocity-fit matrix, its closed-form lateral LQR (:func:`~coworld_rl.rewards.simulate.lateral_command`
itself, which is array-agnostic, called on floats) and the same tridiagonal curvature system (solved with LAPACK's
``gtsv``
instead of the vectorised Thomas sweep). ``tests/test_planning_env.py`` checks it against
``simulate`` to 1e-9, and the lateral command against the scorer's bit for bit.

Two lateral laws (``track(..., controller=)``, ``PlanningConfig.controller``; docs/closed_loop_controller.md):

* ``navsim-lqr`` — NAVSIM's one-step lateral LQR, the scorer's (the open-loop benchmark always uses it);
* ``feedforward`` — the env's closed-loop law: curvature feed-forward from the same fitted curvature
  profile plus critically damped feedback on the lateral and heading errors
  (:func:`feedforward_command`). Everything else (reference, velocity and curvature fits,
  longitudinal LQR, bicycle, actuator lags) is the scorer's in both.

Frames: the plan's ego frame (origin at the ego centre at replanning time, +y to the driver's
right). States are rear-axle quantities as in the scorer (rear axle at ``(-L/2, 0, 0)`` at t0).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_banded
from scipy.linalg.lapack import dgtsv as _GTSV

from coworld_rl.rewards import scorer as sc
from coworld_rl.rewards import simulate as sim
from coworld_rl.rewards.loop_reference import reference
from coworld_rl.rewards.savgol import savgol_matrix_np
from coworld_rl.types import DT_SIM, S_STATES

_KEYS = ("x", "y", "heading", "vx", "ax", "steering", "steering_rate", "yaw_rate", "yaw_acc")


def _pv(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _curvature_profile(ref: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Same system as :func:`~coworld_rl.rewards.simulate.fit_curvature_profile` for one candidate."""
    dh = _pv(np.diff(ref[:, 2]))
    dt = DT_SIM
    q = sim.CURVATURE_RATE_PENALTY / dt**4
    diag = v * v + 2 * q
    diag[0] = v[0] ** 2 + q + sim.INITIAL_CURVATURE_PENALTY / dt**2
    diag[-1] = v[-1] ** 2 + q
    rhs = v * dh
    if not (np.isfinite(diag).all() and np.isfinite(rhs).all()):
        n = len(diag)
        ab = np.empty((3, n))
        ab[0], ab[1], ab[2] = -q, diag, -q
        return solve_banded((1, 1), ab, rhs) / dt  # raises on non-finite input, as it always did
    # LAPACK's gtsv, which solve_banded((1, 1), ...) calls with these same bands, without its checks
    off = np.full(len(diag) - 1, -q)
    _, _, _, x, info = _GTSV(off, diag, off, rhs)
    if info != 0:
        raise np.linalg.LinAlgError("singular curvature system")
    return x / dt


FF_DISTANCE = 4.0
"""Default shortest settling distance (m) of :func:`feedforward_command`'s feedback."""
FF_TIME = 0.5
"""Settling time (s) of the feedback: the distance is ``max(FF_DISTANCE, FF_TIME * v)`` (a fixed
distance is unstable at highway speed, where one 0.1 s step covers most of it)."""
FF_RESPONSE = 0.2
"""Time constant (s) of the steering's approach to the wanted angle (one step would be the bicycle's
0.07 s lag, with yaw accelerations past the comfort bound at every knot of the linear reference)."""
_STEER_LAG = DT_SIM / (DT_SIM + sim.STEERING_TIME_CONSTANT)


def feedforward_command(
    e_lat: float, e_head: float, steer: float, kappa: float, wheelbase: float, d: float, response: float = FF_RESPONSE
) -> float:
    """Steering-rate command of the env's ``feedforward`` lateral law.

    Kinematic bicycle on the rear axle: ``d e_lat / ds = e_head``, ``d e_head / ds = tan(steer) / L - kappa_ref``.
    The wanted curvature ``kappa_ref - e_lat / d^2 - 2 e_head / d`` (``kappa`` = the reference curvature
    previewed by the steering's delay, plus critically damped feedback settling within about ``d``
    metres) gives the wanted steering ``atan(L kappa)``; the rate command approaches it with time
    constant ``response`` (at least the one step the bicycle's first-order steering lag allows).
    """
    want = math.atan(wheelbase * (kappa - e_lat / (d * d) - 2.0 * e_head / d))
    return (want - steer) / max(DT_SIM * _STEER_LAG, response)


CONTROLLERS = ("navsim-lqr", "feedforward")
"""Lateral laws of :func:`track`: NAVSIM's LQR (the scorer's) and curvature feed-forward + state feedback."""


def track(
    plan: np.ndarray,
    init: dict[str, float],
    length: float,
    steps: int = S_STATES - 1,
    controller: str = "navsim-lqr",
    lookahead: float = FF_DISTANCE,
    settle_time: float = FF_TIME,
    response: float = FF_RESPONSE,
) -> dict[str, np.ndarray]:
    """Track ``plan (T, 3)`` centre poses (0.5 ... 4 s, ego frame) for ``steps`` 0.1 s steps.

    ``init`` holds the t0 rear-axle state (``vx, ax, steering, yaw_rate``; x, y, heading are the
    rear axle at ``(-L/2, 0, 0)``); ``length`` is the wheelbase (= ego length, see
    :mod:`~coworld_rl.rewards.simulate`). Returns ``(steps + 1,)`` arrays for ``x, y, heading, vx,
    ax, steering, steering_rate, yaw_rate, yaw_acc`` (row 0 = t0), equal to the first rows of the
    scorer's ``simulate`` with ``controller="navsim-lqr"``. ``controller="feedforward"`` keeps the
    reference, the fits, the longitudinal LQR and the bicycle and replaces the lateral LQR by
    :func:`feedforward_command` with settling distance ``max(lookahead, settle_time * v)`` (m) and
    steering time constant ``response`` (s), previewing the curvature by ``1 + response / 0.1`` steps.
    """
    if controller not in CONTROLLERS:
        raise ValueError(f"track: controller must be one of {CONTROLLERS}, got {controller!r}")
    feedforward = controller == "feedforward"
    preview = 1 + int(round(max(response, 0.0) / DT_SIM))
    dt = DT_SIM
    ref = reference(np.asarray(plan, np.float64), length / 2)  # (S, 3) rear-axle reference
    n = len(ref) - 1
    disp = np.diff(ref[:, :2], axis=0)
    h = ref[:-1, 2]
    fit = sim.velocity_fit_matrix_np() @ (disp[:, 0] * np.cos(h) + disp[:, 1] * np.sin(h))
    v_prof = np.concatenate([fit[:1], fit[0] + dt * np.cumsum(fit[1:])])
    k_prof = _curvature_profile(ref, v_prof)
    ref_idx, window = _window_index(n)
    # every step's window features in one product (one product per step cost 0.2 ms a plan; the
    # rounding differs from it in the last bits, as the scorer's batched products do: the tracker
    # test holds the states to the scorer's within 1e-9)
    kfeats = (k_prof[window[:steps]] @ _W5).tolist()
    wheelbase = float(length)
    x, y, hd = -length / 2, 0.0, 0.0
    v, acc, steer, yaw = (float(init[k]) for k in ("vx", "ax", "steering", "yaw_rate"))
    # Python floats in the loop (the same IEEE doubles as numpy scalars, without numpy's scalar
    # dispatch); the constant factors are hoisted, each expression keeps the scorer's order
    v_ref_list = v_prof[ref_idx].tolist()
    k_list = k_prof.tolist()
    ref_list = ref.tolist()
    stop_v, stop_gain, max_steer = sim.STOPPING_VELOCITY, sim.STOPPING_GAIN, sim.MAX_STEERING
    b_long = sim.HORIZON * dt
    long_gain = -(b_long * sim.Q_LONG)
    long_den = b_long * sim.Q_LONG * b_long + sim.R_LONG
    acc_lag = dt / (dt + sim.ACCEL_TIME_CONSTANT)
    steer_lag = dt / (dt + sim.STEERING_TIME_CONSTANT)
    pi, two_pi = math.pi, 2 * math.pi
    sin, cos, tan = math.sin, math.cos, math.tan
    xs, ys, hs, vs, accs, steers, srs, yaws, yaw_accs = [x], [y], [hd], [v], [acc], [steer], [0.0], [yaw], [0.0]
    for i in range(steps):
        rx, ry, rh = ref_list[i]
        dx, dy = x - rx, y - ry
        e_lat = -dx * sin(rh) + dy * cos(rh)
        e_head = (hd - rh + pi) % two_pi - pi
        v_ref = v_ref_list[i]
        if v_ref <= stop_v and v <= stop_v:
            a_cmd, sr_cmd = -stop_gain * (v - v_ref), 0.0
        else:
            a_cmd = long_gain * (v - v_ref) / long_den
            if feedforward:
                d = max(lookahead, settle_time * v)
                kappa = k_list[min(i + preview, n - 1)]
                sr_cmd = feedforward_command(e_lat, e_head, steer, kappa, wheelbase, d, response)
            else:
                sr_cmd = sim.lateral_command(e_lat, e_head, steer, v, a_cmd, kfeats[i], wheelbase)
        # bicycle: the scorer's explicit Euler on the old state, first-order actuator lags
        acc_new = acc + acc_lag * (a_cmd - acc)
        steer_upd = steer + steer_lag * (steer + dt * sr_cmd - steer)
        sr = (steer_upd - steer) / dt
        x, y = x + v * cos(hd) * dt, y + v * sin(hd) * dt
        hd = (hd + v * tan(steer) / wheelbase * dt + pi) % two_pi - pi
        v = v + acc_new * dt
        steer_new = min(max(steer + sr * dt, -max_steer), max_steer)
        yaw_new = v * tan(steer_new) / wheelbase
        yaw_acc = (yaw_new - yaw) / dt
        acc, steer, yaw = acc_new, steer_new, yaw_new
        xs.append(x), ys.append(y), hs.append(hd), vs.append(v), accs.append(acc), steers.append(steer)
        srs.append(sr), yaws.append(yaw), yaw_accs.append(yaw_acc)
    cols = (xs, ys, hs, vs, accs, steers, srs, yaws, yaw_accs)
    return {k: np.asarray(col) for k, col in zip(_KEYS, cols)}


_W5 = sim._lateral_coefficients()[0]
_WINDOWS: dict[int, tuple] = {}


def _window_index(n: int) -> tuple:
    """The scorer's window indices for ``n`` steps (cached: the same arrays every step)."""
    if n not in _WINDOWS:
        _WINDOWS[n] = sim._window_index(n)
    return _WINDOWS[n]


def rear_to_centre(x: np.ndarray, y: np.ndarray, heading: np.ndarray, length: float) -> np.ndarray:
    """``(..., 3)`` centre poses from rear-axle states."""
    d = length / 2
    return np.stack([x + d * np.cos(heading), y + d * np.sin(heading), heading], -1)


def comfort(ax: np.ndarray, heading: np.ndarray) -> float:
    """The scorer's v1 comfort (:func:`coworld_rl.rewards.scorer.comfort_v1`, ``ay = 0`` as the
    tracker's states carry) on one ``(S,)`` state sequence, with the same Savitzky–Golay matrices
    and NAVSIM's 8-decimal rounding; 1.0 inside every bound, else 0.0."""
    n = len(ax)
    sg = lambda y, w, p, d=0: np.round(savgol_matrix_np(n, w, p, d, sc.DT if d else 1.0) @ y, 8)  # noqa: E731
    yaw = heading - 2 * np.pi * np.concatenate([[0.0], np.cumsum(np.round(np.diff(heading) / (2 * np.pi)))])
    lon = sg(ax, n, 2)
    jerk = sg(sg(np.abs(ax), 8, 2), n, 2, 1)
    lon_jerk = sg(sg(ax, 8, 2), n, 2, 1)
    yaw_acc, yaw_rate = sg(yaw, 5, 3, 2), sg(yaw, 5, 2, 1)
    ok = (
        ((lon > sc.LON_ACC[0]) & (lon < sc.LON_ACC[1])).all()
        and (np.abs(jerk) < sc.JERK).all()
        and (np.abs(lon_jerk) < sc.LON_JERK).all()
        and (np.abs(yaw_acc) < sc.YAW_ACC).all()
        and (np.abs(yaw_rate) < sc.YAW_RATE).all()
    )
    return float(ok)
