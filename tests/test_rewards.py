"""Scorer tests: hand-built scenes for each sub-metric, batched == per-candidate loop, Savitzky-Golay
matrices == scipy, error cases, metric cache and the PDM-Closed-style planner."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from coworld_rl.rewards import (
    ConstantVelocityPlanner,
    LogReplayPlanner,
    PDMClosedPlanner,
    ScoringContext,
    is_challenging,
    metric_cache,
    pdm_closed,
    score,
)
from coworld_rl.rewards.geometry import cos_angle_to
from coworld_rl.rewards.loop_reference import score_loop
from coworld_rl.rewards.savgol import savgol_matrix_np
from coworld_rl.testing import synthetic_scene, synthetic_scenes
from coworld_rl.types import DT_SIM, S_STATES, T_PLAN

T_PLAN_S = np.arange(1, T_PLAN + 1) * 0.5
T_SIM = np.arange(S_STATES) * DT_SIM


def make_scene(lanes_y=(0.0, 4.0), speed=20.0, agents=(), future=None, lane_slope=0.0, width=4.0):
    """Straight road along +x. ``agents``: list of dicts with ``x, y`` (at t=0), ``vx`` and
    optional ``decel`` (braking until stopped). ``future (T, 3)`` defaults to constant speed."""
    base = synthetic_scene(0, n_agents=1, speed=max(speed, 0.1))
    xs = np.arange(-60.0, 200.0 + 1e-6, 2.0)
    lanes = np.stack([np.stack([xs, y + lane_slope * xs], -1) for y in lanes_y]).astype(np.float32)
    n_l, n_p = lanes.shape[:2]
    boxes, vels = [], []
    for a in agents:
        v0, dec = a["vx"], a.get("decel", 0.0)
        t_stop = v0 / dec if dec > 0 else np.inf
        t = np.minimum(T_SIM, t_stop)
        x = a["x"] + v0 * t - 0.5 * dec * t**2
        v = np.where(T_SIM < t_stop, v0 - dec * T_SIM, 0.0)
        boxes.append(
            np.stack([x, np.full_like(x, a["y"]), np.zeros_like(x), np.full_like(x, 5.0), np.full_like(x, 2.0)], -1)
        )
        vels.append(np.stack([v, np.zeros_like(v)], -1))
    if agents:
        ag = np.stack(boxes, 1).astype(np.float32)
        av = np.stack(vels, 1).astype(np.float32)
    else:
        ag = np.zeros((S_STATES, 0, 5), np.float32)
        av = np.zeros((S_STATES, 0, 2), np.float32)
    if future is None:
        future = np.stack([speed * T_PLAN_S, np.zeros(T_PLAN), np.zeros(T_PLAN)], -1)
    on_cl = np.zeros(n_l, bool)
    on_cl[int(np.argmin(np.abs(np.asarray(lanes_y))))] = True
    hist = np.stack([speed * np.arange(-3, 1) * 0.5, np.zeros(4), np.zeros(4)], -1).astype(np.float32)
    return base.replace(
        velocity=np.array([speed, 0.0], np.float32),
        history=hist,
        future=np.asarray(future, np.float32),
        agents=ag,
        agents_valid=np.ones(ag.shape[:2], bool),
        agents_velocity=av,
        lanes=lanes,
        lanes_valid=np.ones((n_l, n_p), bool),
        lane_widths=np.full((n_l, n_p), width, np.float32),
        lane_on_route=np.ones(n_l, bool),
        lane_on_centerline=on_cl,
        lane_in_junction=np.zeros(n_l, bool),
        lane_speed_limit=np.full(n_l, 30.0, np.float32),
        reference_progress=50.0,
    )


def cv_plan(speed, y=0.0):
    return np.stack([speed * T_PLAN_S, np.full(T_PLAN, y), np.zeros(T_PLAN)], -1)


def score_one(scene, plan, **kw):
    res = score([scene], torch.as_tensor(np.asarray(plan, np.float64))[None, None], **kw)
    return {k: float(res[k][0, 0]) for k in res}


# ------------------------------------------------------------------------------------ NC / TTC
def test_front_collision_is_at_fault():
    scene = make_scene(agents=[{"x": 20.0, "y": 0.0, "vx": 10.0}])
    r = score_one(scene, cv_plan(20.0))
    assert r["nc"] == 0.0 and r["ttc"] == 0.0 and r["pdms"] == 0.0


def test_rear_ended_while_stopped_is_not_at_fault():
    scene = make_scene(speed=0.0, agents=[{"x": -20.0, "y": 0.0, "vx": 10.0}])
    r = score_one(scene, np.zeros((T_PLAN, 3)))
    assert r["nc"] == 1.0  # STOPPED_EGO
    assert r["ttc"] == 1.0  # ego speed below 5e-3: every TTC event is skipped


def test_rear_ended_while_moving_is_active_rear():
    scene = make_scene(speed=5.0, agents=[{"x": -15.0, "y": 0.0, "vx": 15.0}])
    r = score_one(scene, cv_plan(5.0))
    assert r["nc"] == 1.0


def test_lateral_contact_at_fault_only_when_straddling():
    agent = [{"x": -1.0, "y": 1.9, "vx": 20.0}]
    inside = make_scene(lanes_y=(0.0, 4.0), agents=agent)  # ego inside its lane
    straddle = make_scene(lanes_y=(-2.0, 2.0), agents=agent)  # ego centred on the lane boundary
    assert score_one(inside, cv_plan(20.0))["nc"] == 1.0
    r = score_one(straddle, cv_plan(20.0))
    assert r["nc"] == 0.0 and r["dac"] == 1.0


def test_ttc_with_braking_lead_car():
    # the lead brakes at 6.5 m/s^2, the ego plan at 4 m/s^2: no contact, but a projected one
    lead = [{"x": 30.0, "y": 0.0, "vx": 20.0, "decel": 6.5}]
    scene = make_scene(agents=lead)
    brake = np.stack([20 * T_PLAN_S - 2 * T_PLAN_S**2, np.zeros(T_PLAN), np.zeros(T_PLAN)], -1)
    r = score_one(scene, brake)
    assert r["nc"] == 1.0 and r["ttc"] == 0.0
    # a car far ahead never triggers it
    assert score_one(make_scene(agents=[{"x": 90.0, "y": 0.0, "vx": 20.0}]), brake)["ttc"] == 1.0


def test_dead_ahead_angle_is_not_nan():
    one = torch.tensor([1.0], dtype=torch.float64)
    zero = torch.zeros(1, dtype=torch.float64)
    c = cos_angle_to(
        one * math.cos(0.3), one * math.sin(0.3), zero, zero, one * 10 * math.cos(0.3), one * 10 * math.sin(0.3)
    )
    assert torch.isfinite(c).all() and c.item() == pytest.approx(1.0)
    assert math.acos(c.item()) == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------------------------ DAC / DDC / LK
@pytest.mark.parametrize("lane_y, expect", [(1.0, 1.0), (1.005, 1.0), (1.02, 0.0)])
def test_dac_boundary_tolerance(lane_y, expect):
    # one 4 m lane; the 2 m ego's left edge sits at y = -1; the lane edge at lane_y - 2
    scene = make_scene(lanes_y=(lane_y,), speed=0.0)
    assert score_one(scene, np.zeros((T_PLAN, 3)))["dac"] == expect


def test_one_corner_off_road():
    # a slightly tilted lane: only the rear-left corner is 5 cm outside
    scene = make_scene(lanes_y=(1.0,), speed=0.0, lane_slope=-0.02)
    ctx = ScoringContext.from_scenes([scene])
    from coworld_rl.rewards.scorer import area_flags, ego_geometry, simulate_candidates

    geo = ego_geometry(ctx, simulate_candidates(ctx, torch.zeros(1, 1, T_PLAN, 3, dtype=torch.float64)))
    from coworld_rl.rewards.scorer import _lane_hits

    c = geo["corners"][0, 0, 0]
    hits = _lane_hits(ctx.lanes, c[None, :, 0], c[None, :, 1], 1)[0, :, 0]
    # ring order FL, RL, RR, FR with "left" at +90 deg (+y, the driver's right here): only the
    # rear corner at y = -1 is off
    assert hits.tolist() == [True, True, False, True]
    assert area_flags(ctx, geo)["non_drivable"].all()
    assert score_one(scene, np.zeros((T_PLAN, 3)))["dac"] == 0.0


def test_adjacent_lane_boundary_is_drivable_and_lane_change_hits_lk():
    scene = make_scene(lanes_y=(0.0, 4.0))
    # change to the right lane within 1 s and stay: drivable, but >0.5 m off the centreline > 2 s
    y = np.clip(T_PLAN_S / 1.0, 0, 1) * 4.0
    plan = np.stack([20 * T_PLAN_S, y, np.zeros(T_PLAN)], -1)
    r = score_one(scene, plan)
    assert r["dac"] == 1.0 and r["ddc"] == 1.0 and r["lk"] == 0.0
    assert score_one(scene, cv_plan(20.0))["lk"] == 1.0


def test_ddc_against_route():
    scene = make_scene(lanes_y=(0.0, 4.0))
    scene = scene.replace(lane_on_route=np.array([True, False]))
    plan = np.stack([20 * T_PLAN_S, np.clip(T_PLAN_S / 1.0, 0, 1) * 4.0, np.zeros(T_PLAN)], -1)
    assert score_one(scene, plan)["ddc"] == 0.0  # ~20 m/s in a non-route lane for > 1 s


# ------------------------------------------------------------------------------------ comfort / EP
def test_harsh_braking_and_yawing_fail_comfort():
    scene = make_scene()
    assert score_one(scene, cv_plan(20.0))["comfort"] == 1.0
    stop = np.stack([np.minimum(20 * T_PLAN_S - 10 * T_PLAN_S**2, 10.0), np.zeros(T_PLAN), np.zeros(T_PLAN)], -1)
    assert score_one(scene, stop)["comfort"] == 0.0
    yaw = cv_plan(20.0)  # yawing: the planned heading flips between +-0.45 rad every 0.5 s
    yaw[:, 2] = 0.45 * (-1.0) ** np.arange(T_PLAN)
    assert score_one(scene, yaw)["comfort"] == 0.0


def test_ep_threshold_and_ratio():
    scene = make_scene()
    r = score_one(scene, cv_plan(20.0), reference_progress=torch.tensor([160.0]))
    assert r["ep"] == pytest.approx(r["progress"] / 160.0) and 0.4 < r["ep"] < 0.6
    slow = cv_plan(0.75)  # ~3 m of progress; reference 4 m: the max is under 5 m -> EP = 1
    r = score_one(make_scene(speed=0.75), slow, reference_progress=torch.tensor([4.0]))
    assert r["progress"] < 5.0 and r["ep"] == 1.0
    r = score_one(make_scene(speed=0.75), slow, reference_progress=torch.tensor([20.0]))
    assert r["ep"] == pytest.approx(r["progress"] / 20.0)


def test_ec_needs_previous_states():
    scene = make_scene()
    plan = torch.as_tensor(cv_plan(20.0))[None, None]
    res = score([scene], plan, return_states=True)
    assert res["ec"].item() == 1.0
    same = score([scene], plan, previous_states=res.states)
    assert same["ec"].item() == 1.0
    jerky = {k: v.clone() for k, v in res.states.items()}
    jerky["heading"] = jerky["heading"] + 0.2 * torch.sin(torch.arange(S_STATES) * 0.8)
    assert score([scene], plan, previous_states=jerky)["ec"].item() == 0.0
    # the previous frame's plan, simulated from the previous scene (0.5 s earlier, 10 m behind)
    assert score([scene], plan, previous_plan=([scene], plan))["ec"].item() == 1.0
    weave = cv_plan(20.0)
    weave[:, 2] = 0.45 * (-1.0) ** np.arange(T_PLAN)
    assert score([scene], plan, previous_plan=([scene], torch.as_tensor(weave)[None, None]))["ec"].item() == 0.0


# ------------------------------------------------------------------------------------ parity
def test_savgol_matrices_match_scipy():
    from scipy.signal import savgol_filter

    rng = np.random.default_rng(0)
    for n, w, p, d in [
        (41, 41, 2, 0),
        (41, 8, 2, 0),
        (41, 41, 2, 1),
        (55, 15, 2, 1),
        (41, 5, 2, 1),
        (41, 5, 3, 2),
        (36, 5, 2, 2),
        (55, 8, 2, 0),
    ]:
        y = rng.normal(size=(3, n))
        want = savgol_filter(y, window_length=min(w, n), polyorder=p, deriv=d, delta=0.1, axis=-1)
        got = y @ savgol_matrix_np(n, w, p, d, 0.1).T
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-10)


def test_batched_equals_per_candidate_loop():
    rng = np.random.default_rng(1)
    scenes = [
        make_scene(agents=[{"x": 25.0, "y": 0.0, "vx": 12.0}, {"x": -10.0, "y": 4.0, "vx": 24.0}]),
        make_scene(lanes_y=(-2.0, 2.0), agents=[{"x": -1.0, "y": 1.9, "vx": 20.0}]),
        *synthetic_scenes(2, seed=3),
    ]
    g = 5
    fut = np.stack([s.future for s in scenes]).astype(np.float64)[:, None].repeat(g, 1)
    traj = (
        fut * rng.uniform(0.3, 1.1, (len(scenes), g, 1, 1))
        + rng.normal(0, 0.3, fut.shape) * np.linspace(0.1, 1.5, T_PLAN)[:, None]
    )
    traj[:, 0, :, 1] += np.linspace(0, 5, T_PLAN)
    ref = np.array([60.0, 70.0, 40.0, 3.0])
    got = score(scenes, torch.as_tensor(traj), reference_progress=torch.as_tensor(ref))
    want = score_loop(scenes, traj, reference_progress=ref)
    assert {k: float(np.mean(want[k])) for k in ("nc", "dac", "comfort")} != {"nc": 1.0, "dac": 1.0, "comfort": 1.0}
    for k, v in want.items():
        np.testing.assert_allclose(got[k].numpy(), v, atol=1e-9, err_msg=k)


def test_scene_batch_input_matches_scene_list():
    from coworld_rl.data import collate

    scenes = synthetic_scenes(2, seed=5)
    traj = torch.as_tensor(np.stack([s.future for s in scenes]), dtype=torch.float64)[:, None]
    a = score(scenes, traj, reference_progress=torch.tensor([50.0, 50.0]))
    b = score(collate(scenes, frames=False), traj, reference_progress=torch.tensor([50.0, 50.0]))
    assert all(torch.equal(a[k], b[k]) for k in a) and set(a) >= {"nc", "pdms", "epdms", "lk", "hc", "ec"}


def test_chunking_and_context_reuse_do_not_change_scores(monkeypatch):
    from coworld_rl.rewards import scorer

    scenes = synthetic_scenes(3, seed=11)
    traj = torch.as_tensor(np.stack([s.future for s in scenes]), dtype=torch.float64)[:, None].repeat(1, 7, 1, 1)
    traj = traj + torch.randn(traj.shape, dtype=torch.float64) * 0.5
    ctx = ScoringContext.from_scenes(scenes)
    ref = torch.full((3,), 50.0, dtype=torch.float64)
    a = score(ctx, traj, reference_progress=ref)
    monkeypatch.setattr(scorer, "CANDIDATE_CHUNK", 4)
    b = score(ctx, traj, reference_progress=ref)
    for k in a:
        torch.testing.assert_close(a[k], b[k])


# ------------------------------------------------------------------------------------ errors
def test_bad_inputs_raise_clear_errors():
    scene = make_scene()
    ok = torch.as_tensor(cv_plan(20.0))[None, None]
    with pytest.raises(ValueError, match="NaN"):
        score([scene], ok.clone().index_fill_(2, torch.tensor([3]), float("nan")))
    with pytest.raises(ValueError, match=r"\(B, G, T, 3\)"):
        score([scene], ok[0])
    with pytest.raises(ValueError, match="horizon"):
        score([scene], ok[:, :, :6])
    with pytest.raises(ValueError, match="B=2"):
        score([scene], ok.repeat(2, 1, 1, 1))
    with pytest.raises(ValueError, match="metric_cache"):
        score([scene.replace(reference_progress=float("nan"))], ok)


# ------------------------------------------------------------------------------------ planners / cache
def test_reference_planners_and_metric_cache():
    scenes = synthetic_scenes(4, seed=2)
    for planner in (LogReplayPlanner(), ConstantVelocityPlanner(), PDMClosedPlanner()):
        plan = planner.plan(scenes)
        assert plan.shape == (4, T_PLAN, 3) and torch.isfinite(plan).all()
    cached = metric_cache(scenes, batch_size=3)
    assert [s.scene_id for s in cached] == [s.scene_id for s in scenes]
    for s in cached:
        assert s.reference_progress > 0 and 0 <= s.cv_pdms <= 1 and 0 <= s.expert_pdms <= 1
        assert isinstance(is_challenging(s), bool)
    assert math.isnan(scenes[0].reference_progress)  # copies, inputs untouched
    with pytest.raises(ValueError, match="metric_cache"):
        is_challenging(scenes[0])
    s = cached[0].replace(cv_pdms=0.5, expert_pdms=0.9)
    assert is_challenging(s) and not is_challenging(s, cv_max=0.4) and not is_challenging(s, expert_min=0.95)


def test_pdm_closed_prefers_centreline_on_ties_and_brakes_for_a_stopped_car():
    free = make_scene(lanes_y=(-4.0, 0.0, 4.0))
    out = pdm_closed(ScoringContext.from_scenes([free]))
    assert int(out["index"][0]) == 0  # offset 0, fastest fraction
    # a stopped car 30 m ahead of an ego at 10 m/s (IDM's decel_max 3 m/s^2 needs ~17 m)
    blocked = make_scene(lanes_y=(-4.0, 0.0, 4.0), speed=10.0, agents=[{"x": 30.0, "y": 0.0, "vx": 0.0}])
    res = pdm_closed(ScoringContext.from_scenes([blocked]))
    assert res["plan"][0, -1, 0] < 25.0  # brakes behind the car
    r = score([blocked], res["plan"][:, None], reference_progress=res["reference_progress"])
    assert r["nc"].item() == 1.0


def test_expert_log_scores_high_on_synthetic_scenes():
    scenes = metric_cache(synthetic_scenes(6, seed=4))
    assert np.mean([s.expert_pdms for s in scenes]) >= 0.9


def test_navsim_lqr_lags_then_overshoots_a_lane_change():
    # NAVSIM's tracker constants are kept: a smooth 2 s, 4 m lane change at 25 m/s lags ~0.9 m
    # mid-manoeuvre and overshoots the target lane centre by ~0.6 m (the pitfall)
    v = 25.0
    frac = np.clip(T_PLAN_S / 2.0, 0, 1)
    y = 4.0 * (3 * frac**2 - 2 * frac**3)
    dy = 4.0 * (6 * frac - 6 * frac**2) / 2.0 * (T_PLAN_S <= 2.0)
    plan = np.stack([v * T_PLAN_S, y, np.arctan2(dy, v)], -1)
    res = score([make_scene(speed=v)], torch.as_tensor(plan)[None, None], return_states=True)
    st = res.states
    cy = (st["y"] + 2.5 * torch.sin(st["heading"]))[0, 0].numpy()
    fr = np.clip(T_SIM / 2.0, 0, 1)
    lag = (4.0 * (3 * fr**2 - 2 * fr**3) - cy).max()
    assert 0.5 < lag < 1.5 and 0.3 < (cy - 4.0).max() < 1.2
    assert res["dac"].item() == 1.0 and res["comfort"].item() == 1.0


def test_lane_bitmask_path_equals_boolean_path():
    import dataclasses

    from coworld_rl.rewards.scorer import area_flags, ego_geometry, simulate_candidates

    scenes = [make_scene(lanes_y=(-2.0, 2.0)), make_scene(lanes_y=(0.0, 4.0, 8.0)), *synthetic_scenes(2, seed=8)]
    scenes[1] = scenes[1].replace(
        lane_on_route=np.array([True, True, False]), lane_in_junction=np.array([False, True, False])
    )
    ctx = ScoringContext.from_scenes(scenes)
    traj = (
        ctx.future[:, None].expand(len(scenes), 16, T_PLAN, 3)
        + torch.randn(len(scenes), 16, T_PLAN, 3, dtype=torch.float64) * 2
    )
    geo = ego_geometry(ctx, simulate_candidates(ctx, traj))
    assert "inside_bits" in ctx.lanes
    fast = area_flags(ctx, geo)
    slow = area_flags(dataclasses.replace(ctx, lanes={k: v for k, v in ctx.lanes.items() if k != "inside_bits"}), geo)
    for k in fast:
        assert torch.equal(fast[k], slow[k]), k
    assert (
        0 < fast["non_drivable"].float().mean() < 1 and fast["multiple_lanes"].any() and fast["centre_junction"].any()
    )


def test_simulator_matches_literal_navsim_loop():
    # closed-form fits / lateral composition == NAVSIM's pinv design matrices and 3x3 products
    from coworld_rl.rewards import simulate as sim
    from coworld_rl.rewards.loop_reference import reference, simulate_one

    rng = np.random.default_rng(0)
    m = 6
    plans = np.cumsum(rng.normal([5, 0, 0], [2, 1, 0.1], (m, T_PLAN, 3)), 1)
    ref = sim.reference_poses(torch.as_tensor(plans), torch.full((m,), 2.5, dtype=torch.float64))
    init = {k: torch.zeros(m, dtype=torch.float64) for k in sim.STATE_KEYS}
    init.update(
        x=torch.full((m,), -2.5, dtype=torch.float64),
        vx=torch.as_tensor(rng.uniform(0, 20, m)),
        steering=torch.as_tensor(rng.uniform(-0.3, 0.3, m)),
        ax=torch.as_tensor(rng.uniform(-1, 1, m)),
    )
    st = sim.simulate(ref, init, torch.full((m,), 5.0, dtype=torch.float64))
    for i in range(m):
        r = reference(plans[i], 2.5)
        np.testing.assert_allclose(ref[i].numpy(), r, atol=1e-12)
        lit = simulate_one(r, {k: float(v[i]) for k, v in init.items()}, 5.0)
        for k in sim.STATE_KEYS:
            np.testing.assert_allclose(st[k][i].numpy(), lit[k], atol=1e-9, err_msg=k)


# ------------------------------------------------------------------------------------ centreline order
def _merge_scene_stored_out_of_order():
    """A merge: the ego's ramp lane (C, x -60..40) continues into the merge lane (A, x 40..200);
    the main lane B (y = -4) runs beside. Stored in road-network order [A, B, C]: the ego's own
    lane last, as envs/cutting.py stores a merge ramp."""
    base = make_scene(lanes_y=(0.0,), speed=20.0)
    xa, xb, xc = np.arange(40.0, 200.1, 2.0), np.arange(-60.0, 200.1, 2.0), np.arange(-60.0, 40.1, 2.0)
    polys = [
        np.stack([xa, np.zeros_like(xa)], -1),
        np.stack([xb, np.full_like(xb, -4.0)], -1),
        np.stack([xc, np.zeros_like(xc)], -1),
    ]
    p = max(len(q) for q in polys)
    lanes = np.zeros((3, p, 2), np.float32)
    valid = np.zeros((3, p), bool)
    for i, q in enumerate(polys):
        lanes[i, : len(q)], valid[i, : len(q)] = q, True
    return base.replace(
        lanes=lanes,
        lanes_valid=valid,
        lane_widths=np.full((3, p), 4.0, np.float32),
        lane_on_route=np.ones(3, bool),
        lane_on_centerline=np.array([True, False, True]),
        lane_in_junction=np.zeros(3, bool),
        lane_speed_limit=np.full(3, 30.0, np.float32),
    )


def test_centreline_follows_successors_not_storage_order():
    from coworld_rl.rewards.centerline import check_centerline, scene_chain

    scene = _merge_scene_stored_out_of_order()
    assert scene_chain(scene) == [2, 0]
    assert check_centerline(scene) == []
    assert check_centerline(scene, [0, 2])  # storage order: jumps back 260 m and revisits itself
    scene = metric_cache([scene])[0]
    assert scene.reference_progress > 70.0  # was 0 with the storage order: EP = 1 for every plan
    r = score_one(scene, scene.future)  # log replay: 80 m along a straight centreline
    assert r["progress"] == pytest.approx(80.0, abs=0.5)
    assert r["ep"] == pytest.approx(min(1.0, r["progress"] / scene.reference_progress)) and r["ep"] > 0.85
    assert score_one(scene, cv_plan(10.0))["ep"] < 0.7  # a slower plan makes less progress (EP is not 1 for all)


def test_centreline_square_step_join_and_check_failures():
    from coworld_rl.rewards.centerline import chain_lanes, check_polyline

    x0, x1 = np.arange(-40.0, 40.1, 2.0), np.arange(40.0, 120.1, 2.0)
    ramp = np.stack([x0, np.zeros_like(x0)], -1)
    main = np.stack([x1, np.full_like(x1, -4.0)], -1)  # starts beside the ramp's end (a merge lane ending)
    other = np.stack([x1[::-1], np.full_like(x1, 8.0)], -1)  # oncoming: never a successor
    lanes = np.stack([main, other, ramp])
    valid, widths = np.ones(lanes.shape[:2], bool), np.full(lanes.shape[:2], 4.0)
    assert chain_lanes(lanes, valid, widths, None, np.ones(3, bool), rear_axle=(-2.5, 0.0)) == [2, 0]
    assert check_polyline(np.concatenate([ramp, main])) == []
    assert "folds back" in check_polyline(np.concatenate([ramp, ramp[::-1][1:]]))[0]
    loop = np.stack([30 * np.cos(np.linspace(0, 2.1 * np.pi, 80)), 30 * np.sin(np.linspace(0, 2.1 * np.pi, 80))], -1)
    assert any("revisits" in p for p in check_polyline(loop))


# ------------------------------------------------------------------------------------ fast path, device
def test_fast_path_and_float32_simulation_keep_every_sub_metric():
    """Reduced CI version of bench/scorer.py's comparison (the bench runs it on the tiny test split)."""
    scenes = metric_cache(synthetic_scenes(3, seed=21, split="test"))
    rng = np.random.default_rng(0)
    fut = np.stack([s.future for s in scenes]).astype(np.float64)[:, None]
    traj = fut * rng.uniform(0.5, 1.3, (3, 24, 1, 1)) + rng.normal(0, 0.5, (3, 24, T_PLAN, 3)) * [1.0, 1.0, 0.05]
    ctx = ScoringContext.from_scenes(scenes)
    ref = score(ctx, torch.as_tensor(traj))
    fast = score(ctx, torch.as_tensor(traj), fast=True)
    f32 = score(ctx, torch.as_tensor(traj), sim_dtype=torch.float32)
    for k in ref:
        assert torch.equal(ref[k], fast[k]), k
    for k in ("nc", "dac", "ddc", "ttc", "ttc_v2", "comfort", "lk", "hc", "ec"):
        assert torch.equal(ref[k], f32[k]), k
    assert torch.allclose(ref["pdms"], f32["pdms"], atol=1e-5)
    assert 0.0 < float(ref["nc"].mean()) and float(ref["pdms"].std()) > 0.05  # the candidates do differ


def test_scorer_runs_on_the_contexts_device():
    """Tensors are created on the context's device (CUDA when given); CI checks the same code path
    with an explicit CPU device, and CUDA against CPU where one is present."""
    scenes = metric_cache(synthetic_scenes(2, seed=3, split="test"))
    plans = torch.as_tensor(np.stack([s.future for s in scenes]), dtype=torch.float64)[:, None]
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    base = score(ScoringContext.from_scenes(scenes), plans)
    for dev in devices:
        ctx = ScoringContext.from_scenes(scenes, device=dev)
        assert all(v.device.type == dev.type for v in (ctx.agents, ctx.lanes["features"], ctx.centerline["start"]))
        res = score(ctx, plans, return_states=True)
        assert res["pdms"].device.type == dev.type and res.states["x"].device.type == dev.type
        for k in base:
            assert torch.allclose(base[k], res[k].cpu(), atol=1e-9), (dev, k)
