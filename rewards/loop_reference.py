"""A plain per-candidate numpy implementation of the scorer, written the way NAVSIM's code reads.

It exists to check the batched torch scorer (tests) and to time it against (``bench/scorer.py``).
Everything is literal: ``np.interp`` for the reference, NAVSIM's least-squares design matrices with
``np.linalg.pinv``, the lateral LQR as 3x3 matrix products, sequential NC / TTC loops with ignore
lists, a brute-force lane test over every segment, polygon intersection by edge crossings and
vertex containment (not SAT), and ``scipy.signal.savgol_filter`` for comfort. Only the scene
preparation helpers (agents extension, past states, centreline) are shared with the batched code.
"""

from __future__ import annotations

import numpy as np
from scipy.signal import savgol_filter

from coworld_rl.rewards import scorer as S
from coworld_rl.rewards import simulate as sim
from coworld_rl.rewards.context import (
    LK_DEVIATION,
    STOPPED_TRACK_SPEED,
    TTC_FRAMES,
    _centerline,
    _extend_agents,
    _past_states,
)
from coworld_rl.rewards.geometry import LANE_TOLERANCE, polyline_segments
from coworld_rl.types import S_STATES, T_PLAN, Scene

DT = 0.1


def _pv(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# ------------------------------------------------------------------------------------- simulation
def reference(plan: np.ndarray, d: float) -> np.ndarray:
    poses = np.concatenate([np.zeros((1, 3)), plan.astype(np.float64)])
    rear = poses.copy()
    rear[:, 0] -= d * np.cos(poses[:, 2])
    rear[:, 1] -= d * np.sin(poses[:, 2])
    t_src = np.arange(T_PLAN + 1) * 0.5
    t = np.arange(S_STATES) * DT
    h = np.unwrap(rear[:, 2])
    return np.stack([np.interp(t, t_src, rear[:, 0]), np.interp(t, t_src, rear[:, 1]), _pv(np.interp(t, t_src, h))], -1)


def _fit_velocity(ref):
    disp = np.diff(ref[:, :2], axis=0)
    n = len(disp)
    y = disp.flatten()
    a = np.zeros((2 * n, n))
    for j, h in enumerate(ref[:n, 2]):
        a[2 * j : 2 * j + 2, 0] = [np.cos(h) * DT, np.sin(h) * DT]
        if j > 0:
            a[2 * j : 2 * j + 2, 1 : 1 + j] = np.array([[np.cos(h) * DT**2], [np.sin(h) * DT**2]])
    band = -np.eye(n - 1)[:-1]
    for i in range(len(band)):
        band[i, i + 1] = 1.0
    r = np.block([np.zeros((len(band), 1)), band])
    x = np.linalg.pinv(a.T @ a + sim.JERK_PENALTY * r.T @ r) @ a.T @ y
    return x[0] + np.insert(np.cumsum(x[1:] * DT), 0, 0.0)


def _fit_curvature(ref, v):
    dh = _pv(np.diff(ref[:, 2]))
    n = len(dh)
    a = np.tril(np.ones((n, n)))
    a[:, 0] = v * DT
    for i, vel in enumerate(v):
        if i:
            a[i, 1:] *= vel * DT**2
    q = sim.CURVATURE_RATE_PENALTY * np.eye(n)
    q[0, 0] = sim.INITIAL_CURVATURE_PENALTY
    x = np.linalg.pinv(a.T @ a + q) @ a.T @ dh
    return x[0] + np.insert(np.cumsum(x[1:] * DT), 0, 0.0)


def simulate_one(ref: np.ndarray, init: dict[str, float], wheelbase: float) -> dict[str, np.ndarray]:
    v_prof = _fit_velocity(ref)
    k_prof = _fit_curvature(ref, v_prof)
    st = {k: [float(init[k])] for k in sim.STATE_KEYS}
    x, y, h, v, acc, steer, yaw = (init[k] for k in ("x", "y", "heading", "vx", "ax", "steering", "yaw_rate"))
    n = len(ref) - 1
    for i in range(n):
        ref_idx = min(i + sim.HORIZON, n - 1)
        v_ref = v_prof[ref_idx]
        curv = k_prof[i:ref_idx]
        curv = np.concatenate([curv, np.full(sim.HORIZON - len(curv), k_prof[ref_idx])])
        dx, dy = x - ref[i, 0], y - ref[i, 1]
        e = np.array([-dx * np.sin(ref[i, 2]) + dy * np.cos(ref[i, 2]), _pv(h - ref[i, 2]), steer])
        if v_ref <= sim.STOPPING_VELOCITY and v <= sim.STOPPING_VELOCITY:
            a_cmd, sr_cmd = -sim.STOPPING_GAIN * (v - v_ref), 0.0
        else:
            bl = sim.HORIZON * DT
            a_cmd = -(bl * sim.Q_LONG) * (v - v_ref) / (bl * sim.Q_LONG * bl + sim.R_LONG)
            am, bm, gm = np.eye(3), np.zeros(3), np.zeros(3)
            for k in range(sim.HORIZON):
                vk = v + k * DT * a_cmd
                mk = np.eye(3)
                mk[0, 1] = vk * DT
                mk[1, 2] = vk * DT / wheelbase
                am, bm, gm = mk @ am, mk @ bm + np.array([0, 0, DT]), mk @ gm + np.array([0, -vk * curv[k] * DT, 0])
            err = am @ e + gm
            err[1], err[2] = _pv(err[1]), _pv(err[2])
            q = np.diag(sim.Q_LAT)
            sr_cmd = float(-(bm @ q @ err) / (bm @ q @ bm + sim.R_LAT))
        acc_new = acc + DT / (DT + sim.ACCEL_TIME_CONSTANT) * (a_cmd - acc)
        ideal = steer + DT * sr_cmd
        upd = steer + DT / (DT + sim.STEERING_TIME_CONSTANT) * (ideal - steer)
        sr = (upd - steer) / DT
        x, y, h_new = x + v * np.cos(h) * DT, y + v * np.sin(h) * DT, _pv(h + v * np.tan(steer) / wheelbase * DT)
        v_new = v + acc_new * DT
        steer_new = float(np.clip(steer + sr * DT, -sim.MAX_STEERING, sim.MAX_STEERING))
        yaw_new = v_new * np.tan(steer_new) / wheelbase
        vals = dict(
            x=x,
            y=y,
            heading=h_new,
            vx=v_new,
            vy=0.0,
            ax=acc_new,
            ay=0.0,
            steering=steer_new,
            steering_rate=sr,
            yaw_rate=yaw_new,
            yaw_acc=(yaw_new - yaw) / DT,
        )
        for k in sim.STATE_KEYS:
            st[k].append(float(vals[k]))
        h, v, acc, steer, yaw = h_new, v_new, acc_new, steer_new, yaw_new
    return {k: np.asarray(val) for k, val in st.items()}


# ------------------------------------------------------------------------------------- geometry
def corners(x, y, h, length, width) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    lon = np.array([1, -1, -1, 1]) * length / 2
    lat = np.array([1, 1, -1, -1]) * width / 2
    return np.stack([x + lon * c - lat * s, y + lon * s + lat * c], -1)


def _seg_cross(p1, p2, q1, q2, eps=1e-9) -> bool:
    def orient(a, b, c):
        return (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])

    def on(a, b, c):
        return (
            min(a[0], b[0]) - eps <= c[0] <= max(a[0], b[0]) + eps
            and min(a[1], b[1]) - eps <= c[1] <= max(a[1], b[1]) + eps
        )

    o1, o2, o3, o4 = orient(p1, p2, q1), orient(p1, p2, q2), orient(q1, q2, p1), orient(q1, q2, p2)
    if ((o1 > eps and o2 < -eps) or (o1 < -eps and o2 > eps)) and (
        (o3 > eps and o4 < -eps) or (o3 < -eps and o4 > eps)
    ):
        return True
    return (
        (abs(o1) <= eps and on(p1, p2, q1))
        or (abs(o2) <= eps and on(p1, p2, q2))
        or (abs(o3) <= eps and on(q1, q2, p1))
        or (abs(o4) <= eps and on(q1, q2, p2))
    )


def _inside_convex(poly, p, eps=1e-9) -> bool:
    signs = []
    for i in range(len(poly)):
        a, b = poly[i], poly[(i + 1) % len(poly)]
        signs.append((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]))
    signs = np.asarray(signs)
    return bool((signs >= -eps).all() or (signs <= eps).all())


def polygons_intersect(p: np.ndarray, q: np.ndarray) -> bool:
    """Convex polygons (or a 2-point segment) intersect, touching included."""
    pe = [(p[i], p[(i + 1) % len(p)]) for i in range(len(p))] if len(p) > 2 else [(p[0], p[1])]
    qe = [(q[i], q[(i + 1) % len(q)]) for i in range(len(q))] if len(q) > 2 else [(q[0], q[1])]
    if any(_seg_cross(a, b, c, d) for a, b in pe for c, d in qe):
        return True
    return (len(q) > 2 and _inside_convex(q, p[0])) or (len(p) > 2 and _inside_convex(p, q[0]))


class LaneMap:
    """Brute-force lane areas (every segment tested), same area definition as geometry.py."""

    def __init__(self, scene: Scene):
        seg = polyline_segments(
            scene.lanes, scene.lanes_valid, scene.lane_widths.astype(np.float64) / 2 + LANE_TOLERANCE
        )
        self.start, self.dir, self.len, self.r0, self.r1, self.owner, self.cs, self.ce, _ = seg
        self.route = scene.lane_on_route
        self.junction = scene.lane_in_junction
        cl = _centerline(scene)
        d = np.diff(cl, axis=0)
        ln = np.hypot(d[:, 0], d[:, 1])
        keep = ln > 1e-6
        self.cl_start, self.cl_dir, self.cl_len = cl[:-1][keep], d[keep] / ln[keep, None], ln[keep]
        self.cl_cum = (np.concatenate([[0.0], np.cumsum(ln)])[:-1])[keep]

    def lanes_at(self, p) -> set[int]:
        rel = p - self.start
        s = (rel * self.dir).sum(-1)
        sc = np.clip(s, 0, self.len)
        dist = np.hypot(*(rel - sc[:, None] * self.dir).T)
        rad = self.r0 + (self.r1 - self.r0) * sc / self.len
        ok = (dist <= rad) & ~(self.cs & (s < -LANE_TOLERANCE)) & ~(self.ce & (s > self.len + LANE_TOLERANCE))
        return set(self.owner[ok].tolist())

    def near_centerline(self, p) -> bool:
        rel = p - self.cl_start
        sc = np.clip((rel * self.cl_dir).sum(-1), 0, self.cl_len)
        return bool((np.hypot(*(rel - sc[:, None] * self.cl_dir).T) <= LK_DEVIATION).any())

    def project(self, p) -> float:
        rel = p - self.cl_start
        sc = np.clip((rel * self.cl_dir).sum(-1), 0, self.cl_len)
        dist = np.hypot(*(rel - sc[:, None] * self.cl_dir).T)
        j = int(np.argmin(dist))
        return float(self.cl_cum[j] + sc[j])


# ------------------------------------------------------------------------------------- metrics
def _cos(h, origin, target):
    v = np.asarray(target) - np.asarray(origin)
    n = np.hypot(*v)
    return 0.0 if n <= 1e-12 else float(np.clip((np.cos(h) * v[0] + np.sin(h) * v[1]) / n, -1, 1))


def _sg(y, window, poly, deriv=0):
    window = min(window, len(y))
    return np.round(savgol_filter(y, window_length=window, polyorder=poly, deriv=deriv, delta=DT), 8)


def _comfort(ax, ay, heading, n_v1: bool, yaw_rate=None, yaw_acc=None, d=0.0) -> float:
    n = len(ax)
    unwrapped = heading - 2 * np.pi * np.concatenate([[0.0], np.cumsum(np.round(np.diff(heading) / (2 * np.pi)))])
    if n_v1:
        lon, lat = _sg(ax, n, 2), _sg(ay, n, 2)
        jerk = _sg(_sg(np.hypot(ax, ay), 8, 2), n, 2, 1)
        lon_jerk = _sg(_sg(ax, 8, 2), n, 2, 1)
    else:
        axc = ax + d * yaw_rate**2 + d * yaw_acc
        lon, lat = _sg(axc, 8, 2), _sg(ay, 8, 2)
        jerk = _sg(_sg(np.hypot(ax, ay), 8, 2), 15, 2, 1)
        lon_jerk = _sg(_sg(axc, 8, 2), 15, 2, 1)
    yacc, yrate = _sg(unwrapped, 5, 3, 2), _sg(unwrapped, 5, 2, 1)
    ok = ((lon > S.LON_ACC[0]) & (lon < S.LON_ACC[1])).all() and (np.abs(lat) < S.LAT_ACC).all()
    ok = ok and (np.abs(jerk) < S.JERK).all() and (np.abs(lon_jerk) < S.LON_JERK).all()
    ok = ok and (np.abs(yacc) < S.YAW_ACC).all() and (np.abs(yrate) < S.YAW_RATE).all()
    return float(ok)


def raw_one(scene: Scene, plan: np.ndarray, lane_map: LaneMap | None = None, prev_states: dict | None = None) -> dict:
    """Every raw sub-metric of one candidate (see scorer.raw_metrics)."""
    lm = lane_map or LaneMap(scene)
    length, width = float(scene.ego_size[0]), float(scene.ego_size[1])
    d = length / 2
    ref = reference(plan, d)
    init = {k: 0.0 for k in sim.STATE_KEYS}
    init.update(
        x=-d,
        vx=float(scene.velocity[0]),
        ax=float(scene.acceleration[0]),
        ay=float(scene.acceleration[1]),
        steering=float(scene.steering),
        yaw_rate=float(scene.yaw_rate),
    )
    st = simulate_one(ref, init, length)
    n = S_STATES
    cx, cy = st["x"] + d * np.cos(st["heading"]), st["y"] + d * np.sin(st["heading"])
    speed = np.hypot(st["vx"], st["vy"])
    boxes = [corners(cx[t], cy[t], st["heading"][t], length, width) for t in range(n)]
    agents, valid, _ = _extend_agents(scene, TTC_FRAMES)
    first = scene.agents_valid.argmax(0)
    v_first = scene.agents_velocity[first, np.arange(scene.num_agents)]
    stopped = np.hypot(v_first[:, 0], v_first[:, 1]) <= STOPPED_TRACK_SPEED
    # ego areas per state
    nondrivable, multi, oncoming, cjunc, rjunc = [], [], [], [], []
    for t in range(n):
        lanes = [lm.lanes_at(c) for c in boxes[t]]
        nondrivable.append(any(len(l) == 0 for l in lanes))
        union = set().union(*lanes)
        full = set.intersection(*lanes)
        multi.append(len(union) > 1 and not full)
        cl = lm.lanes_at(np.array([cx[t], cy[t]]))
        rl = lm.lanes_at(np.array([st["x"][t], st["y"][t]]))
        oncoming.append(not any(lm.route[i] for i in cl))
        cjunc.append(any(lm.junction[i] for i in cl))
        rjunc.append(any(lm.junction[i] for i in rl))

    def agent_poly(f, i):
        a = agents[f, i]
        return corners(a[0], a[1], a[2], a[3], a[4])

    # NC: NAVSIM's loop with an ignore list
    nc, ignore = 1.0, set()
    for t in range(n):
        for i in range(scene.num_agents):
            if i in ignore or not valid[t, i] or not polygons_intersect(boxes[t], agent_poly(t, i)):
                continue
            h = st["heading"][t]
            rear = (st["x"][t], st["y"][t])
            if speed[t] <= S.STOPPED_EGO_SPEED:
                ignore.add(i)
                continue
            if stopped[i]:
                nc = 0.0
                continue
            if _cos(h, rear, agents[t, i, :2]) < S.COS_BEHIND:
                ignore.add(i)
                continue
            bumper = boxes[t][[0, 3]]
            if polygons_intersect(bumper, agent_poly(t, i)) or multi[t] or nondrivable[t]:
                nc = 0.0
                ignore.add(i)
                continue
            ignore.add(i)

    def ttc(last: int) -> float:
        ign = set()
        for t in range(last + 1):
            for k in S.TTC_OFFSETS:
                if speed[t] < S.TTC_STOPPED_SPEED:
                    continue
                shift = k * DT * speed[t]
                poly = boxes[t] + shift * np.array([np.cos(st["heading"][t]), np.sin(st["heading"][t])])
                for i in range(scene.num_agents):
                    f = t + k
                    if i in ign or not valid[f, i] or not polygons_intersect(poly, agent_poly(f, i)):
                        continue
                    c = _cos(st["heading"][t], (st["x"][t], st["y"][t]), agents[f, i, :2])
                    if c > S.COS_AHEAD or ((multi[t] or nondrivable[t] or rjunc[t]) and c >= S.COS_BEHIND):
                        return 0.0
                    ign.add(i)
        return 1.0

    out = {"nc": nc, "ttc": ttc(n - 1), "ttc_v2": ttc(S.TTC_V2_LAST_STEP), "dac": float(not any(nondrivable))}
    dist = [0.0] + [
        float(np.hypot(cx[t] - cx[t - 1], cy[t] - cy[t - 1])) if oncoming[t] and not cjunc[t] else 0.0
        for t in range(1, n)
    ]
    worst = max(sum(dist[max(0, t - S.DDC_HORIZON) : t + 1]) for t in range(n))
    out["ddc"] = 1.0 if worst < S.DDC_COMPLIANCE else (0.5 if worst < S.DDC_VIOLATION else 0.0)
    out["progress"] = max(0.0, lm.project(np.array([cx[-1], cy[-1]])) - lm.project(np.array([cx[0], cy[0]])))
    lk, cnt = 1.0, 0
    for t in range(n):
        if cjunc[t]:
            continue
        cnt = cnt + 1 if not lm.near_centerline(np.array([cx[t], cy[t]])) else 0
        if cnt >= S.LK_STEPS:
            lk = 0.0
            break
    out["lk"] = lk
    out["comfort"] = _comfort(st["ax"], st["ay"], st["heading"], True)
    past = _past_states(scene)
    cat = {k: np.concatenate([past[k], st[k]]) for k in ("heading", "ax", "ay", "yaw_rate", "yaw_acc")}
    out["hc"] = _comfort(cat["ax"], cat["ay"], cat["heading"], False, cat["yaw_rate"], cat["yaw_acc"], d)
    out["ec"] = 1.0
    if prev_states is not None:

        def feats(ax, ay, hd):
            acc = _sg(np.hypot(ax, ay), 8, 2)
            un = hd - 2 * np.pi * np.concatenate([[0.0], np.cumsum(np.round(np.diff(hd) / (2 * np.pi)))])
            return [acc, _sg(acc, 15, 2, 1), _sg(un, 5, 2, 1), _sg(un, 5, 2, 2)]

        cur = feats(st["ax"][:-5], st["ay"][:-5], st["heading"][:-5])
        old = feats(prev_states["ax"][5:], prev_states["ay"][5:], prev_states["heading"][5:])
        lim = list(S.EC_LIMITS.values())
        out["ec"] = float(all(np.sqrt(np.mean((a - b) ** 2)) <= l for a, b, l in zip(cur, old, lim)))
    out["states"] = st
    return out


def score_loop(
    scenes: list[Scene], trajectories: np.ndarray, reference_progress=None, human_filter: bool = True
) -> dict[str, np.ndarray]:
    """``trajectories (B, G, T, 3)`` -> dict of ``(B, G)`` arrays, one candidate at a time."""
    b, g = trajectories.shape[:2]
    keys = (
        "nc",
        "dac",
        "ddc",
        "ttc",
        "ep",
        "comfort",
        "pdms",
        "lk",
        "hc",
        "ec",
        "epdms",
        "progress",
        "ttc_v2",
        "ep_v2",
        "epdms_star",
    )
    out = {k: np.zeros((b, g)) for k in keys}
    for i, scene in enumerate(scenes):
        lm = LaneMap(scene)
        ref = float(scene.reference_progress if reference_progress is None else reference_progress[i])
        human = raw_one(scene, scene.future, lm) if human_filter else None
        for j in range(g):
            r = raw_one(scene, np.asarray(trajectories[i, j], np.float64), lm)
            p = r["progress"]
            m1 = r["nc"] * r["dac"]
            m2 = m1 * r["ddc"]
            big1, big2 = max(ref, p * m1), max(ref, p * m2)
            ep = p * m1 / big1 if big1 > S.PROGRESS_DISTANCE_THRESHOLD else float(m1 > 0)
            ep2 = min(max(p / big2, 0.0), 1.0) if big2 > S.PROGRESS_DISTANCE_THRESHOLD else 1.0
            pdms = m1 * (5 * ep + 5 * r["ttc"] + 2 * r["comfort"]) / 12

            def ep_of(m):
                return (
                    m["nc"]
                    * m["dac"]
                    * m["ddc"]
                    * (5 * ep2 + 5 * m["ttc_v2"] + 2 * m["lk"] + 2 * r["hc"] + 2 * r["ec"])
                    / 16
                )

            filt = {
                k: (1.0 if human is not None and human[k] == 0 else r[k]) for k in ("nc", "dac", "ddc", "ttc_v2", "lk")
            }
            vals = dict(r, ep=ep, ep_v2=ep2, pdms=pdms, epdms=ep_of(filt), epdms_star=ep_of(r))
            for k in keys:
                out[k][i, j] = vals[k]
    return out
