"""From planned poses to 41 simulated ego states: interpolation, NAVSIM's LQR tracker and
kinematic bicycle, batched over candidates in float64 (pdms_report.md §2).

Reference point. Scenes store *vehicle-centre* poses. highway-env's vehicle is a kinematic bicycle
with the centre of gravity half-way between the axles and wheelbase = LENGTH (5 m): its centre
moves along heading + slip angle ``beta = atan(tan(delta)/2)`` with yaw rate ``v sin(beta)/(L/2)``.
That is *exactly* a rear-axle bicycle (rear axle ``L/2`` behind the centre, moving along the
heading at speed ``v cos(beta)``, yaw rate ``v_r tan(delta)/L``). So, as NAVSIM does with its
rear-axle poses, the scorer converts every pose to the rear axle (``centre - L/2 (cos, sin)``),
tracks and propagates rear-axle states with wheelbase ``L = ego length``, and converts back to the
centre for boxes. Every other constant is NAVSIM's (gains, horizon, penalties, time constants).

Initial state (row 0): rear axle at ``(-L/2, 0, 0)``, speed = the centre velocity's component along
the heading (= the rear-axle speed), longitudinal and lateral acceleration, steering angle and yaw
rate from the scene. (NAVSIM's ego states carry steering 0 and yaw rate 0 only because nuPlan logs
lack them; we have them.)

Exactness notes.
* Velocity fit: NAVSIM solves ``pinv(A^T A + l R^T R) A^T y`` per proposal. With unit heading
  vectors, ``A^T A = L^T L`` for a fixed lower-triangular ``L`` and ``A^T y = L^T p`` with ``p`` the
  displacements projected on the headings, so the solve is one constant 40x40 matrix.
* Curvature fit: ``A = diag(v) L``; in the variables ``z = L x`` (curvature x dt per step) the
  normal equations are tridiagonal and are solved exactly (Thomas algorithm, vectorised over
  candidates). ``pinv`` equals the inverse here because both systems are positive definite.
* Lateral LQR: the 10-step composition of ``I + [[0, v dt, 0], [0, 0, v dt / L], [0, 0, 0]]`` is
  written in closed form (polynomials in speed and acceleration, see :func:`lateral_command`)
  instead of 10 matrix products.
The per-candidate reference loop (:mod:`coworld_rl.rewards.loop_reference`) keeps NAVSIM's literal
pinv / matrix-product form and the tests compare both.

The 40 simulation steps are a closed-loop recursion (each command depends on the last state), so
they are one loop over time; everything inside is batched over all candidates.
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import torch

from coworld_rl.types import DT_PLAN, DT_SIM, S_STATES, T_PLAN

# --- NAVSIM BatchLQRTracker defaults (batch_lqr.py L61-74) ---------------------------------------
Q_LONG = 10.0
R_LONG = 1.0
Q_LAT = (1.0, 10.0, 0.0)
R_LAT = 1.0
HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2
# --- NAVSIM BatchKinematicBicycleModel (batch_kinematic_bicycle.py L34-51) ----------------------
MAX_STEERING = math.pi / 3
ACCEL_TIME_CONSTANT = 0.2
STEERING_TIME_CONSTANT = 0.05

STATE_KEYS = ("x", "y", "heading", "vx", "vy", "ax", "ay", "steering", "steering_rate", "yaw_rate", "yaw_acc")
"""Keys of a simulated-state dict; each value is ``(..., S)`` float64 (rear-axle quantities)."""


def principal_value(a: torch.Tensor) -> torch.Tensor:
    """Wrap to [-pi, pi) as nuPlan's ``principal_value``."""
    return (a + math.pi) % (2 * math.pi) - math.pi


def unwrap(a: torch.Tensor) -> torch.Tensor:
    """``np.unwrap`` along the last axis."""
    d = torch.diff(a, dim=-1)
    dd = principal_value(d)
    dd = torch.where((dd == -math.pi) & (d > 0), torch.full_like(dd, math.pi), dd)
    corr = dd - d
    corr = torch.where(d.abs() < math.pi, torch.zeros_like(corr), corr)
    return torch.cat([a[..., :1], a[..., :1] + torch.cumsum(d + corr, -1)], -1)


@cache
def interpolation_matrix_np() -> np.ndarray:
    """``(S, T+1)`` linear interpolation from poses at 0, 0.5, ..., 4.0 s to 0, 0.1, ..., 4.0 s."""
    t_src = np.arange(T_PLAN + 1) * DT_PLAN
    t_dst = np.arange(S_STATES) * DT_SIM
    m = np.zeros((S_STATES, T_PLAN + 1))
    for i, t in enumerate(t_dst):
        j = min(int(np.floor(t / DT_PLAN + 1e-9)), T_PLAN - 1)
        w = (t - t_src[j]) / DT_PLAN
        m[i, j], m[i, j + 1] = 1 - w, w
    return m


def centre_to_rear(poses: torch.Tensor, rear_offset: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` centre poses -> rear-axle poses; ``rear_offset`` broadcasts to ``(...)``."""
    c, s = torch.cos(poses[..., 2]), torch.sin(poses[..., 2])
    return torch.stack([poses[..., 0] - rear_offset * c, poses[..., 1] - rear_offset * s, poses[..., 2]], -1)


def reference_poses(plan: torch.Tensor, rear_offset: torch.Tensor) -> torch.Tensor:
    """NAVSIM's ``transform_trajectory`` + ``get_trajectory_as_array`` on centre-pose plans.

    ``plan (M, T, 3)`` centre poses at 0.5 ... 4 s in the current ego frame, ``rear_offset (M,)``.
    Returns ``(M, S, 3)`` rear-axle reference poses at 0 ... 4 s (linear in x, y and unwrapped
    heading, heading wrapped back), starting at the current rear axle ``(-offset, 0, 0)``.
    """
    m = plan.shape[0]
    zero = torch.zeros(m, 1, 3, dtype=plan.dtype, device=plan.device)
    poses = centre_to_rear(torch.cat([zero, plan], 1), rear_offset[:, None])
    heading = unwrap(poses[..., 2])
    w = torch.as_tensor(interpolation_matrix_np(), dtype=plan.dtype, device=plan.device)
    xy = torch.einsum("st,mtc->msc", w, poses[..., :2])
    h = principal_value(heading @ w.T)
    return torch.cat([xy, h[..., None]], -1)


def reference_rows(plan: torch.Tensor, rear_offset: torch.Tensor) -> torch.Tensor:
    """:func:`reference_poses` time-major for the fused simulation: ``(3, S, M)`` rows of rear-axle
    x, y and heading (same values up to rounding: the wraps use :func:`_wrap_`)."""
    m = plan.shape[0]
    poses = torch.cat([torch.zeros(m, 1, 3, dtype=plan.dtype, device=plan.device), plan], 1).permute(
        2, 1, 0
    )  # (3, T+1, M)
    c, s = torch.cos(poses[2]), torch.sin(poses[2])
    x, y = torch.addcmul(poses[0], rear_offset, c, value=-1.0), torch.addcmul(poses[1], rear_offset, s, value=-1.0)
    d = torch.diff(poses[2], dim=0)  # np.unwrap along time
    dd = _wrap_(d.clone())
    dd = torch.where((dd == -math.pi) & (d > 0), math.pi, dd)
    corr = torch.where(d.abs() < math.pi, 0.0, dd - d)
    heading = torch.cat([poses[2][:1], torch.cumsum(d + corr, 0).add_(poses[2][:1])])
    w = torch.as_tensor(interpolation_matrix_np(), dtype=plan.dtype, device=plan.device)
    out = w @ torch.stack([x, y, heading])  # (3, S, M)
    _wrap_(out[2])
    return out


@cache
def _integration_matrix_np(n: int = S_STATES - 1, dt: float = DT_SIM) -> np.ndarray:
    """``L (n, n)``: row j = ``[dt, dt^2 (j ones), 0...]`` (NAVSIM's fit design, unit headings)."""
    m = np.zeros((n, n))
    m[:, 0] = dt
    for j in range(1, n):
        m[j, 1 : j + 1] = dt * dt
    return m


@cache
def velocity_fit_matrix_np(n: int = S_STATES - 1, dt: float = DT_SIM, penalty: float = JERK_PENALTY) -> np.ndarray:
    """``W (n, n)`` with ``[v0, a_0..a_{n-2}] = W p`` (``p`` = displacements along the headings)."""
    lmat = _integration_matrix_np(n, dt)
    band = -np.eye(n - 1)[:-1]
    for i in range(len(band)):
        band[i, i + 1] = 1.0
    r = np.block([np.zeros((len(band), 1)), band])
    return np.linalg.pinv(lmat.T @ lmat + penalty * r.T @ r) @ lmat.T


def fit_velocity_profile(ref: torch.Tensor) -> torch.Tensor:
    """``ref (M, S, 3)`` -> velocity profile ``(M, S-1)`` (NAVSIM batch_lqr_utils L73-132)."""
    disp = torch.diff(ref[..., :2], dim=1)
    h = ref[:, :-1, 2]
    p = disp[..., 0] * torch.cos(h) + disp[..., 1] * torch.sin(h)
    w = torch.as_tensor(velocity_fit_matrix_np(), dtype=ref.dtype, device=ref.device)
    x = p @ w.T
    v0, acc = x[:, :1], x[:, 1:]
    return torch.cat([v0, v0 + DT_SIM * torch.cumsum(acc, 1)], 1)


def fit_curvature_profile(ref: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Curvature profile ``(M, S-1)`` from heading displacements and velocity profile ``v (M, S-1)``.

    Minimises ``||diag(v) L x - dh||^2 + x^T Q x`` (NAVSIM batch_lqr_utils L135-186) through the
    tridiagonal system in ``z = L x`` (see module doc); ``curvature_i = z_i / dt``.
    """
    out_dtype = v.dtype
    # float64 always: at zero speed the system is q * (a path Laplacian) + 1e-8, singular in float32
    # (1e-8 is lost beside q = 100) and the sweep divides 0 by 0 (every stopped plan went NaN)
    dh = principal_value(torch.diff(ref[..., 2].double(), dim=1))
    v = v.double()
    n = dh.shape[1]
    dt = DT_SIM
    q = CURVATURE_RATE_PENALTY / dt**4
    diag = v * v + 2 * q
    diag[:, 0] = v[:, 0] ** 2 + q + INITIAL_CURVATURE_PENALTY / dt**2
    diag[:, -1] = v[:, -1] ** 2 + q
    rhs = (v * dh).T.contiguous()  # (n, M): one contiguous row per unknown
    diag = diag.T.contiguous()
    off = -q  # constant sub/super diagonal
    cp, dp = [off / diag[0]], [rhs[0] / diag[0]]
    for i in range(1, n):  # Thomas forward sweep (over unknowns, vectorised over candidates)
        m = diag[i] - off * cp[-1]
        cp.append(off / m)
        dp.append((rhs[i] - off * dp[-1]) / m)
    z = [dp[-1]]
    for i in range(n - 2, -1, -1):
        z.append(dp[i] - cp[i] * z[-1])
    return (torch.stack(z[::-1], 1) / dt).to(out_dtype)


def _fit_curvature_fused(dh: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """:func:`fit_curvature_profile` (the same system and sweep) time-major and with fused ops:
    ``dh, v (S-1, M)`` heading steps and velocity profile -> curvature profile ``(S-1, M)``. Each
    step of the Thomas sweep is one ``add(alpha=)`` / ``addcmul`` into preallocated rows, ~40%
    fewer ops (same values up to rounding). Solved in float64 whatever the inputs' dtype (see
    :func:`fit_curvature_profile`: the system is singular in float32 at zero speed)."""
    out_dtype = v.dtype
    dh, v = dh.double(), v.double()
    dt = DT_SIM
    q = CURVATURE_RATE_PENALTY / dt**4
    diag = torch.mul(v, v).add_(2 * q)
    diag[0] = v[0] * v[0] + q + INITIAL_CURVATURE_PENALTY / dt**2
    diag[-1] = v[-1] * v[-1] + q
    rhs = torch.mul(v, dh)
    off = -q  # constant sub/super diagonal
    cp, dp = torch.empty_like(diag), torch.empty_like(diag)
    # rows unbound once (per-step Python indexing costs more than the ops at small M)
    diag_r, rhs_r, cp_r, dp_r = diag.unbind(0), rhs.unbind(0), cp.unbind(0), dp.unbind(0)
    torch.div(off, diag_r[0], out=cp_r[0])
    torch.div(rhs_r[0], diag_r[0], out=dp_r[0])
    for i in range(1, len(v)):  # forward sweep: m = diag - off cp, cp = off / m, dp = (rhs - off dp) / m
        m = torch.add(diag_r[i], cp_r[i - 1], alpha=-off)
        torch.div(off, m, out=cp_r[i])
        torch.add(rhs_r[i], dp_r[i - 1], alpha=-off, out=dp_r[i]).div_(m)
    for i in range(len(v) - 2, -1, -1):  # back substitution in place: z_i = dp_i - cp_i z_{i+1}
        dp_r[i].addcmul_(cp_r[i], dp_r[i + 1], value=-1.0)
    return dp.div_(dt).to(out_dtype)


def _window_index(n: int = S_STATES - 1, horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
    steps = np.arange(n)
    ref_idx = np.minimum(steps + horizon, n - 1)
    window = np.minimum(steps[:, None] + np.arange(horizon)[None], ref_idx[:, None])
    return ref_idx, window


@cache
def _lateral_coefficients(n: int = HORIZON, dt: float = DT_SIM) -> tuple[np.ndarray, dict[str, float]]:
    """Constants of the closed-form 10-step lateral composition (see :func:`lateral_command`).

    With ``v_j = v + j dt a`` and ``T_j = sum_{k>j} v_k dt``: ``v_j T_j = dt (al_j v^2 + be_j v a +
    ga_j a^2)``. Returns the ``(n, 5)`` matrix of columns ``[al, be, ga, 1, j]`` (applied to the
    curvature window) and the scalar sums."""
    j = np.arange(n, dtype=np.float64)
    n_after = n - 1 - j
    s_after = np.array([j[k + 1 :].sum() for k in range(n)])
    al, be, ga = n_after, dt * (s_after + j * n_after), dt**2 * j * s_after
    sums = {
        "S": j.sum(),
        "Q": (j**2).sum(),
        "al": al.sum(),
        "be": be.sum(),
        "ga": ga.sum(),
        "jal": (j * al).sum(),
        "jbe": (j * be).sum(),
        "jga": (j * ga).sum(),
    }
    return np.stack([al, be, ga, np.ones(n), j], -1), sums


@cache
def _window_feature_matrix_np(n: int = S_STATES - 1) -> np.ndarray:
    """``(5 n, n)``: row ``c n + i`` maps a curvature profile to feature c of step i's window
    (:func:`curvature_window_features` of ``k[window[i]]``, written as one matrix)."""
    w, _ = _lateral_coefficients()
    _, window = _window_index(n)
    out = np.zeros((5, n, n))
    for i in range(n):
        for j, t in enumerate(window[i]):
            out[:, i, t] += w[j]
    return out.reshape(5 * n, n)


def curvature_window_features(curv_windows: torch.Tensor) -> torch.Tensor:
    """``(..., N)`` curvature windows -> ``(..., 5)`` projections on the closed-form coefficients."""
    w, _ = _lateral_coefficients()
    return curv_windows @ torch.as_tensor(w, dtype=curv_windows.dtype, device=curv_windows.device)


@cache
def lateral_constants() -> tuple[float, ...]:
    """:func:`_lateral_coefficients`' scalar sums ``(S, Q, al, be, ga, jal, jbe, jga)`` as Python
    floats (the same doubles): on the env's one-plan path numpy scalars cost more than the math."""
    _, c = _lateral_coefficients()
    return tuple(float(c[k]) for k in ("S", "Q", "al", "be", "ga", "jal", "jbe", "jga"))


def lateral_command(e_lat, e_head, steer, v, acc, kfeat, wheelbase):
    """One-step lateral LQR (nuPlan ``_lateral_lqr_controller`` + ``_solve_one_step_lqr``).

    ``e_lat, e_head, steer (M,)`` initial lateral state; the linearisation velocities are
    ``v + k dt acc`` (k = 0..N-1, ``v, acc (M,)``); ``kfeat`` = the 5 features of
    :func:`curvature_window_features` of the horizon's curvatures, a sequence of ``(M,)``;
    ``wheelbase (M,)``. Returns the steering-rate command ``(M,)``. Array-agnostic: torch tensors
    for the scorer, Python floats for the env's tracker (:mod:`coworld_rl.rewards.tracking`).

    NAVSIM composes ``A <- M_k A, B <- M_k B + b, g <- M_k g + c_k`` over the 10 steps with
    ``M_k = I + [[0, v_k dt, 0], [0, 0, v_k dt / L], [0, 0, 0]]``; the products are unit upper
    triangular, so ``A e0 + g`` and ``B`` reduce to sums that are polynomials in ``(v, acc)`` with
    constant coefficients (the per-candidate loop reference keeps the literal matrix products).
    """
    dt, n = DT_SIM, HORIZON
    c_s, c_q, c_al, c_be, c_ga, c_jal, c_jbe, c_jga = lateral_constants()
    k_al, k_be, k_ga, k_one, k_j = kfeat
    v2, va, a2 = v * v, v * acc, acc * acc
    a_sum = dt * (n * v + dt * acc * c_s)  # sum_k v_k dt
    vt_sum = dt * (c_al * v2 + c_be * va + c_ga * a2)  # sum_j v_j T_j
    # zero input: lat_N = e_lat + e_head sum a_k + sum_j (b_j steer + c_j) T_j, head_N = e_head + sum inc_j
    lat0 = e_lat + e_head * a_sum + steer * dt / wheelbase * vt_sum - dt * dt * (k_al * v2 + k_be * va + k_ga * a2)
    head0 = e_head + steer * a_sum / wheelbase - dt * (v * k_one + dt * acc * k_j)
    # unit steering-rate input from a zero state
    head_u = dt * dt / wheelbase * (v * c_s + dt * acc * c_q)
    lat_u = dt**3 / wheelbase * (c_jal * v2 + c_jbe * va + c_jga * a2)
    steer_u = n * dt
    err_lat, err_head, err_steer = lat0, principal_value(head0), principal_value(steer)
    q1, q2, q3 = Q_LAT
    btqe = q1 * lat_u * err_lat + q2 * head_u * err_head + q3 * steer_u * err_steer
    btqb = q1 * lat_u**2 + q2 * head_u**2 + q3 * steer_u**2
    return -btqe / (btqb + R_LAT)


def simulate_reference(
    ref: torch.Tensor, init: dict[str, torch.Tensor], wheelbase: torch.Tensor
) -> dict[str, torch.Tensor]:
    """NAVSIM ``PDMSimulator.simulate_proposals``: 40 steps of LQR + kinematic bicycle at 10 Hz,
    one step of the tracker and the bicycle after the other as NAVSIM writes them (the reference
    for :func:`simulate`, ``score(..., reference=True)``).

    ``ref (M, S, 3)`` rear-axle reference poses; ``init`` holds ``(M,)`` tensors for every key of
    :data:`STATE_KEYS` (row 0); ``wheelbase (M,)``. Returns a dict of ``(M, S)`` float64 states.
    """
    dt = DT_SIM
    n_steps = ref.shape[1] - 1
    v_prof = fit_velocity_profile(ref)
    k_prof = fit_curvature_profile(ref, v_prof)
    ref_idx, window = _window_index(n_steps)
    v_ref_all = v_prof[:, ref_idx]  # (M, 40)
    k_feat_all = curvature_window_features(k_prof[:, window])  # (M, 40, 5)
    cols = {key: [init[key]] for key in STATE_KEYS}
    x, y, h = init["x"], init["y"], init["heading"]
    v, acc, steer, yaw = init["vx"], init["ax"], init["steering"], init["yaw_rate"]
    ref_t = ref[:, :n_steps].transpose(0, 1).contiguous()  # (40, M, 3): one row per step
    ref_sin, ref_cos = torch.sin(ref_t[..., 2]), torch.cos(ref_t[..., 2])
    v_ref_all = v_ref_all.T.contiguous()
    k_feat_all = k_feat_all.transpose(0, 1).contiguous()
    for i in range(n_steps):
        # --- tracker (BatchLQRTracker.track_trajectory) ---
        rx, ry, rh = ref_t[i, :, 0], ref_t[i, :, 1], ref_t[i, :, 2]
        dx, dy = x - rx, y - ry
        e_lat = -dx * ref_sin[i] + dy * ref_cos[i]
        e_head = principal_value(h - rh)
        v_ref = v_ref_all[i]
        stop = (v_ref <= STOPPING_VELOCITY) & (v <= STOPPING_VELOCITY)
        b_long = HORIZON * dt
        a_lqr = -(b_long * Q_LONG) * (v - v_ref) / (b_long * Q_LONG * b_long + R_LONG)
        a_cmd = torch.where(stop, -STOPPING_GAIN * (v - v_ref), a_lqr)
        sr_cmd = lateral_command(e_lat, e_head, steer, v, a_cmd, k_feat_all[i].unbind(-1), wheelbase)
        sr_cmd = torch.where(stop, torch.zeros_like(sr_cmd), sr_cmd)
        # --- bicycle (_update_commands + propagate_state), explicit Euler on the old state ---
        acc_new = acc + dt / (dt + ACCEL_TIME_CONSTANT) * (a_cmd - acc)
        steer_ideal = steer + dt * sr_cmd
        steer_upd = steer + dt / (dt + STEERING_TIME_CONSTANT) * (steer_ideal - steer)
        sr = (steer_upd - steer) / dt
        x_new = x + v * torch.cos(h) * dt
        y_new = y + v * torch.sin(h) * dt
        h_new = principal_value(h + v * torch.tan(steer) / wheelbase * dt)
        v_new = v + acc_new * dt
        steer_new = (steer + sr * dt).clamp(-MAX_STEERING, MAX_STEERING)
        yaw_new = v_new * torch.tan(steer_new) / wheelbase
        yaw_acc = (yaw_new - yaw) / dt
        zero = torch.zeros_like(x)
        for key, val in (
            ("x", x_new),
            ("y", y_new),
            ("heading", h_new),
            ("vx", v_new),
            ("vy", zero),
            ("ax", acc_new),
            ("ay", zero),
            ("steering", steer_new),
            ("steering_rate", sr),
            ("yaw_rate", yaw_new),
            ("yaw_acc", yaw_acc),
        ):
            cols[key].append(val)
        x, y, h, v, acc, steer, yaw = x_new, y_new, h_new, v_new, acc_new, steer_new, yaw_new
    return {key: torch.stack(val, 1) for key, val in cols.items()}


def _wrap_(a: torch.Tensor) -> torch.Tensor:
    """:func:`principal_value` in place as ``a - 2 pi floor((a + pi) / 2 pi)`` (what ``remainder``
    computes, at a fifth of its cost on CPU; equal up to the rounding of the division)."""
    turns = torch.add(a, math.pi).mul_(1.0 / (2 * math.pi)).floor_()
    return a.add_(turns, alpha=-2 * math.pi)


def _wrap_round_(a: torch.Tensor, scratch: torch.Tensor) -> torch.Tensor:
    """In-place wrap ``a - 2 pi round(a / 2 pi)`` into ``[-pi, pi]`` using ``scratch`` (same shape):
    three ops and no allocation (:func:`_wrap_`'s value except at exactly +-pi, where it may
    return +pi; the loop's heading errors never sit there)."""
    torch.mul(a, 1.0 / (2 * math.pi), out=scratch).round_()
    return a.add_(scratch, alpha=-2 * math.pi)


STOP_MARGIN = 1e-9
"""m/s: candidates whose linear-recursion speed comes this close to :data:`STOPPING_VELOCITY`
(where the reference speed is that low too) take the step loop (the rounding is ~1e-14)."""


@cache
def _longitudinal_matrix_np(n: int = S_STATES - 1) -> np.ndarray:
    """``(2n, n + 2)``: ``[v_1..v_n, acc_1..acc_n] = P [v_0, acc_0, v_ref_0..v_ref_{n-1}]`` for
    the longitudinal loop without its stopping branch (a linear recursion), built by running
    :func:`_longitudinal`'s update on the unit inputs."""
    dt = DT_SIM
    b_long = HORIZON * dt
    gain = (b_long * Q_LONG) / (b_long * Q_LONG * b_long + R_LONG)
    c_acc = dt / (dt + ACCEL_TIME_CONSTANT)
    unit = np.eye(n + 2)
    v, acc, v_ref = unit[0], unit[1], unit[2:]
    vs, accs = [], []
    for i in range(n):
        acc = acc + c_acc * (-gain * (v - v_ref[i]) - acc)
        v = v + dt * acc
        vs.append(v), accs.append(acc)
    return np.stack(vs + accs)


def _longitudinal_fast(v_ref: torch.Tensor, v0: torch.Tensor, acc0: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """:func:`_longitudinal` (same outputs up to rounding): one matrix product for the candidates
    that never take the stopping branch (reference speed and speed both at most
    :data:`STOPPING_VELOCITY`), the step loop only for the others."""
    n = v_ref.shape[0]
    p = torch.as_tensor(_longitudinal_matrix_np(n), dtype=v_ref.dtype, device=v_ref.device)
    # the rank-2 initial-state part as two broadcast products: MKL's (2n, 2) @ (2, M) product
    # ran ~20x slower than its arithmetic
    out = (p[:, 2:] @ v_ref).addcmul_(p[:, :1], v0).addcmul_(p[:, 1:2], acc0)  # (2n, M)
    v_next, acc_next = out[:n], out[n:]
    v = torch.cat([v0[None], v_next[:-1]])
    b_long = HORIZON * DT_SIM
    a_cmd = (v - v_ref).mul_(-(b_long * Q_LONG) / (b_long * Q_LONG * b_long + R_LONG))
    stop = torch.zeros_like(v_ref, dtype=torch.bool)
    # until its first stop the loop is this linear recursion (up to rounding, << the margin): a
    # candidate can stop only where both speeds come within the margin of the threshold
    near = (v_ref <= STOPPING_VELOCITY) & (v <= STOPPING_VELOCITY + STOP_MARGIN)
    slow = torch.nonzero(near.any(0), as_tuple=True)[0]
    if slow.numel():
        for full, part in zip((v, a_cmd, stop, v_next, acc_next), _longitudinal(v_ref[:, slow], v0[slow], acc0[slow])):
            full[:, slow] = part
    return v, a_cmd, stop, v_next, acc_next


@cache
def _velocity_rows_np(n: int = S_STATES - 1) -> np.ndarray:
    """``(2n, n)``: the velocity profile ``v_0..v_{n-1}`` (rows ``:n``) and the tracker's reference
    speeds ``v[ref_idx]`` (rows ``n:``) from the projected displacements ``p``, i.e.
    :func:`fit_velocity_profile`'s solve and cumulative sum folded into one matrix."""
    w = velocity_fit_matrix_np(n)
    cum = np.zeros((n, n))
    cum[:, 0] = 1.0
    for j in range(1, n):
        cum[j, 1 : j + 1] = DT_SIM
    prof = cum @ w
    ref_idx, _ = _window_index(n)
    return np.concatenate([prof, prof[ref_idx]])


def _longitudinal(v_ref: torch.Tensor, v0: torch.Tensor, acc0: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The longitudinal half of the closed loop, which never reads the lateral state.

    ``v_ref (n, M)`` per-step reference speeds, ``v0, acc0 (M,)``. Returns ``v, a_cmd, stop (n, M)``
    at the start of each step and ``v_next, acc_next (n, M)`` after it."""
    dt = DT_SIM
    b_long = HORIZON * dt
    gain = (b_long * Q_LONG) / (b_long * Q_LONG * b_long + R_LONG)
    c_acc = dt / (dt + ACCEL_TIME_CONSTANT)
    v, acc = v0, acc0
    ref_slow = v_ref <= STOPPING_VELOCITY
    vs, cmds, stops, vn, an = [], [], [], [], []
    for i in range(v_ref.shape[0]):
        err = v - v_ref[i]
        stop = ref_slow[i] & (v <= STOPPING_VELOCITY)
        a_cmd = (
            stop.to(err.dtype).mul_(gain - STOPPING_GAIN).sub_(gain).mul_(err)
        )  # -STOPPING_GAIN err if stopping, else -gain err
        acc = torch.add(acc, a_cmd - acc, alpha=c_acc)
        vs.append(v), cmds.append(a_cmd), stops.append(stop)
        v = torch.add(v, acc, alpha=dt)
        vn.append(v), an.append(acc)
    return tuple(torch.stack(x) for x in (vs, cmds, stops, vn, an))


def simulate(ref: torch.Tensor, init: dict[str, torch.Tensor], wheelbase: torch.Tensor) -> dict[str, torch.Tensor]:
    """:func:`simulate_reference` with the same equations, fused: fewer tensor ops per step.

    Everything runs time-major (``(steps, M)`` rows). The velocity fit, its cumulative sum and
    the tracker's reference speeds are one matrix product (:func:`_velocity_rows_np`); the
    curvature fit is the same Thomas sweep with fused ops (:func:`_fit_curvature_fused`). The
    longitudinal loop (speed, acceleration, stop flag) does not depend on the lateral state, so it
    runs first, as one matrix product for the candidates that never reach the stopping branch
    (:func:`_longitudinal_fast`); every coefficient of the lateral LQR that depends only on speed,
    command, curvature window and reference pose is then computed for all 40 steps at once, and
    the remaining closed loop over ``x, y, heading, steering`` is ~22 fused ops per step
    (``addcmul``, written into the state rows; the heading is wrapped once after the loop)
    instead of ~75. Same inputs and outputs as :func:`simulate_reference`; the values agree to
    rounding (~1e-13 m; the tests and ``bench/scorer.py`` check that no sub-metric changes).
    """
    return simulate_rows(ref.permute(2, 1, 0).contiguous(), init, wheelbase)


def simulate_rows(
    ref_rows: torch.Tensor,
    init: dict[str, torch.Tensor],
    wheelbase: torch.Tensor,
    keys: tuple[str, ...] | None = None,
    rows_out: dict | None = None,
) -> dict[str, torch.Tensor]:
    """:func:`simulate` on time-major reference rows ``(3, S, M)`` (x, y, heading; as
    :func:`reference_rows` returns them). ``keys``: the state keys to return (default all of
    :data:`STATE_KEYS`; each is one ``(M, S)`` transpose, so callers leave out what they never read).
    ``rows_out``: a dict that receives the time-major ``(S, M)`` state rows (every key but ``vy``,
    ``ay``, which are zero after the initial row) and ``"ay0" (M,)``, the initial ``ay``."""
    dt = DT_SIM
    n = ref_rows.shape[1] - 1
    L = wheelbase
    ref = ref_rows  # dtype / device
    # time-major throughout: (steps, M) rows are contiguous, no per-fit transposes
    rx_all, ry_all, rh_all = ref_rows.unbind(0)  # (S, M) each
    rx, ry, rh = rx_all[:n], ry_all[:n], rh_all[:n]
    r_sin, r_cos = torch.sin(rh), torch.cos(rh)
    p = (
        torch.diff(rx_all, dim=0).mul_(r_cos).addcmul_(torch.diff(ry_all, dim=0), r_sin)
    )  # displacement along the heading
    vv = torch.as_tensor(_velocity_rows_np(n), dtype=ref.dtype, device=ref.device) @ p
    v_prof, v_ref = vv[:n], vv[n:]  # (n, M) each
    k_rows = _fit_curvature_fused(_wrap_(torch.diff(rh_all, dim=0)), v_prof)  # (n, M)
    kfeat = (torch.as_tensor(_window_feature_matrix_np(n), dtype=ref.dtype, device=ref.device) @ k_rows).reshape(
        5, n, -1
    )  # (5, n, M)
    v, a_cmd, stop, v_next, acc_next = _longitudinal_fast(v_ref, init["vx"], init["ax"])
    c = _lateral_coefficients()[1]
    coef = _lateral_rows(v, a_cmd, stop, kfeat, rx, ry, r_sin, r_cos, L, c)
    m = rh.shape[1]
    keys = STATE_KEYS if keys is None else keys
    loop_keys = ("x", "y", "heading", "steering", "steering_rate", "vx", "ax", "yaw_rate", "yaw_acc")
    buf = torch.empty(len(loop_keys), n + 1, m, dtype=rh.dtype, device=rh.device)
    row = dict(zip(loop_keys, buf.unbind(0)))
    for key in ("x", "y", "heading", "steering"):
        row[key][0] = init[key]
    tans = torch.empty(n + 1, m, dtype=rh.dtype, device=rh.device)  # tan(steering) per state, kept for the yaw rate
    _lateral_loop(row, tans, rh, r_sin, r_cos, coef)
    _wrap_(row["heading"][1:])
    for key, first, rest in (("vx", init["vx"], v_next), ("ax", init["ax"], acc_next)):
        row[key][0], row[key][1:] = first, rest
    upds, steers = row["steering_rate"], row["steering"]
    upds[0] = init["steering_rate"]
    upds[1:].sub_(steers[:-1]).div_(dt)
    row["yaw_rate"][0] = init["yaw_rate"]
    torch.tan(steers[n], out=tans[n])
    torch.mul(v_next, tans[1:], out=row["yaw_rate"][1:]).div_(L)
    row["yaw_acc"][0] = init["yaw_acc"]
    torch.diff(row["yaw_rate"], dim=0, out=row["yaw_acc"][1:]).div_(dt)
    if rows_out is not None:
        rows_out.update(row, ay0=init["ay"])
    out = {}
    for key in keys:  # candidate-major (M, S): torch's blocked 2-D transpose, one key at a time
        if key in row:
            out[key] = row[key].T.contiguous()
        else:  # vy, ay: zero after the initial row (the initial row keeps the given state, as the reference)
            out[key] = torch.zeros(m, n + 1, dtype=rh.dtype, device=rh.device)
            out[key][:, 0] = init[key]
    return out


def _lateral_rows(v, a_cmd, stop, kfeat, rx, ry, r_sin, r_cos, wheelbase, c: dict) -> dict[str, torch.Tensor]:
    """Every coefficient of :func:`lateral_command` that depends only on speed, command, curvature
    window and reference pose, for all steps at once: ``(n, M)`` rows each (``v, a_cmd, stop``
    from :func:`_longitudinal_fast`, ``kfeat (5, n, M)``, ``rx, ry, r_sin, r_cos (n, M)``,
    ``wheelbase (M,)``, ``c`` the scalar sums of :func:`_lateral_coefficients`). The same
    polynomials as :func:`lateral_command`, factored into fused in-place ops (~40 instead of ~65;
    equal up to rounding)."""
    dt, n_hor = DT_SIM, HORIZON
    L = wheelbase
    k_al, k_be, k_ga, k_one, k_j = kfeat.unbind(0)
    v2, va, a2 = v * v, v * a_cmd, a_cmd * a_cmd
    a_sum = torch.add(v, a_cmd, alpha=dt * c["S"] / n_hor).mul_(dt * n_hor)  # sum_k v_k dt
    steer_gain = (
        torch.mul(v2, c["al"]).add_(va, alpha=c["be"]).add_(a2, alpha=c["ga"]).mul_(dt * dt).div_(L)
    )  # dt / L sum_j v_j T_j
    # e_lat - lat0 terms: -(dt^2 (k_al v2 + k_be va + k_ga a2) + ry cos - rx sin)
    lat_off = torch.mul(k_al, v2).addcmul_(k_be, va).addcmul_(k_ga, a2).mul_(dt * dt)
    lat_off.addcmul_(ry, r_cos).addcmul_(rx, r_sin, value=-1.0).neg_()
    head_const = torch.mul(v, k_one).addcmul_(a_cmd, k_j, value=dt).mul_(dt)
    head_u = torch.add(v, a_cmd, alpha=dt * c["Q"] / c["S"]).mul_(dt * dt * c["S"]).div_(L)
    lat_u = torch.mul(v2, c["jal"]).add_(va, alpha=c["jbe"]).add_(a2, alpha=c["jga"]).mul_(dt**3).div_(L)
    q1, q2, _ = Q_LAT  # q3 = 0: the steering error does not enter the command
    den = torch.mul(lat_u, lat_u).mul_(q1).addcmul_(head_u, head_u, value=q2).add_(R_LAT)
    c_steer = dt / (dt + STEERING_TIME_CONSTANT) * dt  # steer_upd - steer per unit command
    k_lat = lat_u.div_(den).mul_(-c_steer * q1).masked_fill_(stop, 0.0)  # stop: zero steering-rate command
    k_head = head_u.div_(den).mul_(-c_steer * q2).masked_fill_(stop, 0.0)
    v_dt = v * dt
    return {
        "lat_off": lat_off,
        "a_sum": a_sum,
        "steer_gain": steer_gain,
        "steer_head": a_sum / L,
        "head_const": head_const,
        "k_lat": k_lat,
        "k_head": k_head,
        "v_dt": v_dt,
        "yaw_dt": v_dt / L,
    }


def _lateral_loop(
    row: dict[str, torch.Tensor],
    tans: torch.Tensor,
    rh: torch.Tensor,
    r_sin: torch.Tensor,
    r_cos: torch.Tensor,
    coef: dict[str, torch.Tensor],
) -> None:
    """The lateral closed loop over ``x, y, heading, steering`` (state rows ``(S, M)``, row 0 set),
    ~12 fused ops per step written straight into the rows; ``steering_rate`` rows ``1:`` get the
    unclamped steering, ``tans`` rows ``:n`` the tangent of each step's steering. The heading is
    left unwrapped (the caller wraps it once). Rows are unbound once: per-step Python indexing
    costs more than the ops at small M."""
    xs, ys, hs, steers, upds = (row[k].unbind(0) for k in ("x", "y", "heading", "steering", "steering_rate"))
    tan_r, rh_r, sin_r, cos_r = tans.unbind(0), rh.unbind(0), r_sin.unbind(0), r_cos.unbind(0)
    lat_off, a_sum, steer_gain, steer_head, head_const, k_lat, k_head, v_dt, yaw_dt = (
        coef[k].unbind(0)
        for k in ("lat_off", "a_sum", "steer_gain", "steer_head", "head_const", "k_lat", "k_head", "v_dt", "yaw_dt")
    )
    e_head, lat0, head_err, trig, turns = (torch.empty_like(xs[0]) for _ in range(5))
    for i in range(len(rh_r)):
        x, y, h, steer = xs[i], ys[i], hs[i], steers[i]
        _wrap_round_(torch.sub(h, rh_r[i], out=e_head), turns)
        torch.addcmul(lat_off[i], y, cos_r[i], out=lat0).addcmul_(x, sin_r[i], value=-1.0).addcmul_(
            e_head, a_sum[i]
        ).addcmul_(steer, steer_gain[i])
        _wrap_round_(torch.addcmul(e_head, steer, steer_head[i], out=head_err).sub_(head_const[i]), turns)
        upd = torch.addcmul(steer, k_lat[i], lat0, out=upds[i + 1]).addcmul_(k_head[i], head_err)
        torch.addcmul(x, v_dt[i], torch.cos(h, out=trig), out=xs[i + 1])
        torch.addcmul(y, v_dt[i], torch.sin(h, out=trig), out=ys[i + 1])
        torch.addcmul(h, yaw_dt[i], torch.tan(steer, out=tan_r[i]), out=hs[i + 1])  # wrapped once, after the loop
        torch.clamp(upd, -MAX_STEERING, MAX_STEERING, out=steers[i + 1])
