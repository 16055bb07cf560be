"""PlanningEnv: the three env checkers, the tracker against the scorer, tracking tolerance, the
expert's own plan completing a highway episode, and the observation contract."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from coworld_rl.envs.planning import PlanningEnv, to_observation, to_scene
from coworld_rl.envs.scenarios import HighwayConfig, ScenarioConfig
from coworld_rl.rewards.tracking import comfort, track
from coworld_rl.types import Observation

SEED = 10_000_003


def small_env(**kw) -> PlanningEnv:
    """Two-lane sparse highway, short horizon: the checkers reset many times."""
    sc = ScenarioConfig(highway=HighwayConfig(lanes=(2,), gap_range=(55.0, 65.0), warmup_s=1.5))
    kw.setdefault("horizon_s", 1.5)
    return PlanningEnv(family="highway", variant="plain", scenario=sc, **kw)


def cv_plan(obs) -> np.ndarray:
    p = np.zeros((8, 3), np.float32)
    p[:, 0] = float(np.hypot(*obs["velocity"])) * np.arange(1, 9) * 0.5
    return p


def test_gymnasium_check_env():
    from gymnasium.utils.env_checker import check_env

    check_env(small_env(), skip_render_check=True)


def test_sb3_check_env():
    from stable_baselines3.common.env_checker import check_env

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # shape advice for the Dict entries
        check_env(small_env(), warn=True)


def test_torchrl_check_env_specs():
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import check_env_specs

    env = GymWrapper(small_env())
    check_env_specs(env, seed=SEED)
    assert env.action_spec.shape[-2:] == (8, 3)


def test_make_registered_id():
    import gymnasium

    import coworld_rl.envs  # noqa: F401  (registers the ids)

    env = gymnasium.make("coworld/Planning-v0", family="highway", variant="braking_leader", horizon_s=1.0)
    obs, info = env.reset(seed=SEED)
    assert info["variant"] == "braking_leader" and obs["frames"].shape == (4, 3, 64, 64)
    env.close()


def test_tracker_equals_scorer_simulate():
    from coworld_rl.rewards.scorer import comfort_v1
    from coworld_rl.rewards.simulate import STATE_KEYS, reference_poses, simulate

    rng = np.random.default_rng(0)
    for _ in range(3):
        v = rng.uniform(2, 25)
        t = np.arange(1, 9) * 0.5
        plan = np.stack(
            [v * t + rng.normal(0, 1, 8).cumsum(), rng.normal(0, 0.5, 8).cumsum(), rng.normal(0, 0.05, 8).cumsum()], -1
        )
        init = dict(vx=v, ax=rng.normal(), steering=rng.normal(0, 0.02), yaw_rate=rng.normal(0, 0.05))
        ours = track(plan, init, 5.0)
        ti = {k: torch.zeros(1, dtype=torch.float64) for k in STATE_KEYS}
        ti.update(
            x=torch.tensor([-2.5], dtype=torch.float64),
            **{k: torch.tensor([float(x)], dtype=torch.float64) for k, x in init.items()},
        )
        ref = reference_poses(torch.tensor(plan[None]), torch.tensor([2.5], dtype=torch.float64))
        theirs = simulate(ref, ti, torch.tensor([5.0], dtype=torch.float64))
        for k in ("x", "y", "heading", "vx", "ax", "steering", "yaw_rate"):
            np.testing.assert_allclose(ours[k], theirs[k][0].numpy(), atol=1e-9, err_msg=k)
        ax = theirs["ax"]
        assert comfort(ours["ax"], ours["heading"]) == float(comfort_v1(ax, torch.zeros_like(ax), theirs["heading"])[0])


def test_tracking_first_half_second_lands_on_the_plan():
    """Tolerance: after 0.5 s the ego centre is within 0.5 m (and 0.05 rad) of the plan's first
    pose, for lane keeping and for a left lane change (the LQR tracker lags a little)."""
    env = small_env(horizon_s=3.0)
    obs, _ = env.reset(seed=SEED)
    for lateral in (0.0, -1.2):
        plan = cv_plan(obs)
        plan[:, 1] = lateral * np.minimum(np.arange(1, 9) / 4, 1.0)  # -y = left
        origin = env.live.log.pose[env.k, 0].copy()
        obs, _, term, _, info = env.step(plan)
        assert not term, info
        from coworld_rl.frames import world_to_ego_poses

        got = world_to_ego_poses(env.live.log.pose[env.k, 0], origin)
        assert np.hypot(*(got[:2] - plan[0, :2])) < 0.5, (got, plan[0])
        assert abs(got[2] - plan[0, 2]) < 0.05


def test_expert_plan_completes_highway_episode():
    env = small_env(horizon_s=5.0)
    obs, _ = env.reset(seed=SEED)
    steps, total = 0, 0.0
    while True:
        obs, r, term, trunc, info = env.step(env.expert_plan())
        steps, total = steps + 1, total + r
        if term or trunc:
            break
    assert trunc and not info["crashed"] and not info["offroad"], info
    assert steps == 10 and total / steps > 0.8
    assert set(info["rewards"]) == {"nc", "dac", "ep", "ttc", "comfort"}


def test_observation_has_no_future_and_rebuilds():
    env = small_env()
    obs, _ = env.reset(seed=SEED)
    assert env.observation_space.contains(obs)
    o = to_observation(obs)
    assert isinstance(o, Observation) and o.agents.shape[0] == 1
    for name in ("future", "future_frames", "events", "variant"):
        assert not hasattr(o, name)
    np.testing.assert_array_equal(o.image, obs["frames"][-1])
    sc = to_scene(obs)
    # agents at t0 are the observation's; later states are a constant-velocity forecast
    np.testing.assert_allclose(sc.agents[0], o.agents[0])
    np.testing.assert_allclose(sc.agents[10, :, :2], o.agents[0, :, :2] + 1.0 * o.agents_velocity[0], atol=1e-4)


def test_live_observation_keeps_the_agents_within_agent_range_whatever_range_cuts_scenes():
    """One rule for both paths: Observation.from_scene keeps the objects within AGENT_RANGE at t0,
    so the live env does too, even when a longer CutConfig.agent_range cuts the scenes; a shorter
    one is refused (its scenes would hold only the far objects that come near later)."""
    from coworld_rl.envs.cutting import CutConfig
    from coworld_rl.types import AGENT_RANGE

    env = PlanningEnv(family="highway", variant="plain", cut=CutConfig(agent_range=AGENT_RANGE + 120))
    obs, _ = env.reset(seed=SEED)
    beyond = 0
    for _ in range(4):
        valid = obs["agents_valid"].astype(bool)
        assert valid.any()
        assert (np.hypot(*obs["agents"][valid, :2].T) < AGENT_RANGE).all()
        log, k = env.live.log, env.k
        d = np.hypot(*(log.pose[k, 1:, :2] - log.pose[k, 0, :2]).T)
        beyond += int((log.present[k, 1:] & (d >= AGENT_RANGE) & (d < AGENT_RANGE + 120)).sum())
        obs, *_ = env.step(cv_plan(obs))
    assert beyond > 0  # the longer range had objects to leak
    with pytest.raises(ValueError, match="CutConfig.agent_range"):
        CutConfig(agent_range=AGENT_RANGE - 20)


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="PlanningConfig.variant"):
        PlanningEnv(family="merge", variant="braking_leader")


def test_ttc_prefilter_gives_the_box_test_answer():
    """The ttc part's shortcuts (circumradius prefilter, numpy separating axes with a margin) never
    change the answer of the scorer's torch box test, also for boxes that exactly touch."""
    from coworld_rl.rewards.step import plan_meets_forecast

    rng = np.random.default_rng(0)
    hits = 0
    for i in range(300):
        n, na = 20, int(rng.integers(1, 6))
        t = np.arange(1, n + 1) * 0.1
        v = rng.uniform(0, 20)
        ego = np.stack([v * t, rng.normal(0, 0.3) * t, np.full(n, rng.normal(0, 0.05))], 1)
        # agents placed so that many pass just beside the ego's path (boxes grazing / missing)
        agents = np.column_stack(
            [
                rng.uniform(-10, 50, na),
                rng.uniform(-6, 6, na),
                rng.uniform(-np.pi, np.pi, na),
                rng.uniform(2, 12, na),
                rng.uniform(1, 3, na),
            ]
        )
        vel = rng.normal(0, 8, (na, 2))
        if i % 3 == 0:  # an agent abreast, its side exactly on the ego's side (or 1e-7 m off) at t = 0.5 s
            k = 4
            agents[0] = (ego[k, 0], ego[k, 1] + 2.0 + rng.choice([0.0, 1e-7, -1e-7]), ego[k, 2], 5.0, 2.0)
            agents[0, :2] -= (ego[k + 1, :2] - ego[k, :2]) / 0.1 * t[k]
            vel[0] = (ego[k + 1, :2] - ego[k, :2]) / 0.1
        a = plan_meets_forecast(ego, 5.0, 2.0, agents, vel, prefilter=True)
        assert a == plan_meets_forecast(ego, 5.0, 2.0, agents, vel, prefilter=False)
        hits += a
    assert 20 < hits < 280  # both answers occur


def test_tracker_lateral_command_is_the_scorers_bit_for_bit():
    """The lateral LQR on the tracker's Python floats gives the doubles of numpy float64 scalars
    (the scorer's ``lateral_command`` on numpy, what the tracker called before it went to floats)."""
    from coworld_rl.rewards.simulate import lateral_command

    rng = np.random.default_rng(0)
    for _ in range(2000):
        e_lat, e_head, steer, v, acc = (rng.normal(size=5) * rng.choice([1e-3, 1.0, 30.0], 5)).tolist()
        kfeat, wheelbase = (rng.normal(size=5) * 0.05).tolist(), float(rng.uniform(3, 6))
        ours = lateral_command(e_lat, e_head, steer, v, acc, kfeat, wheelbase)
        f = np.float64
        on_numpy = lateral_command(f(e_lat), f(e_head), f(steer), f(v), f(acc), [f(k) for k in kfeat], f(wheelbase))
        assert type(ours) is float and ours == float(on_numpy)


def test_route_progress_searches_only_near_chunks_with_the_same_answer():
    """Progress along a highway route (searched by chunks) equals the search over every segment,
    at random points, on vertices and on segment midpoints."""
    from coworld_rl.rewards.step import _polyline_progress

    env = PlanningEnv(family="highway", variant="cut_in", horizon_s=1.0)
    env.reset(seed=SEED)
    route, rng = env.route, np.random.default_rng(0)
    pts = route.points
    assert len(route.starts) >= route.MIN_CHUNKS  # the chunked search runs
    q = pts[rng.integers(0, len(pts), 400)] + rng.normal(0, 1, (400, 2)) * rng.choice([0.01, 1.0, 10.0], (400, 1))
    q = np.concatenate([q, pts[::97], 0.5 * (pts[:-1] + pts[1:])[::89]])
    for p in q:
        assert route.progress(p) == _polyline_progress(pts, route.cum, p)


def test_roundabout_expert_stays_on_road_through_the_entry_connector():
    """Issue 11: the expert entering the ring (seed 10_000_005) drives inside the entry connector
    (2 m wider than the lanes) while its nearest lane-centre sample is the ring's; the drivable-area
    test is the union of all lanes, not the nearest sample's lane."""
    env = PlanningEnv(family="roundabout", variant="right", ego_driver="expert", horizon_s=6.0)
    env.reset(seed=10_000_005)
    pose = np.array([[8.8, 24.86, -0.71]])  # the expert's own pose at 6.1 s, in the connector
    r = env.cutter.renderer
    d, i = r.tree.query(env._corners(pose).reshape(-1, 2), k=1)
    assert (d > r.half_width[i] + env.cfg.offroad_tolerance).any()  # the nearest-sample rule flags it
    assert env._on_road(pose).all()
    assert not env._on_road(pose + [[4.0, 4.0, 0.0]]).any()  # 4 m further out is off the road
    while True:
        _, _, term, trunc, info = env.step(np.zeros((8, 3), np.float32))
        if term or trunc:
            break
    assert trunc and not info["offroad"] and not info["crashed"], info


def test_roundabout_log_replay_takes_its_exit():
    """Issue 11: the tracked expert (log replay) lags on the ring and, at the exit (seed 10_000_002,
    ~10 s), lies nearer the ring lane than the exit lane; the expert's plan keeps to the route's
    lane instead of re-routing around the ring, so the ego leaves by the exit, on the road."""
    env = PlanningEnv(family="roundabout", variant="right", horizon_s=11.0)
    env.reset(seed=10_000_002)
    while True:
        _, _, term, trunc, info = env.step(env.expert_plan())
        if term or trunc:
            break
    assert not info["offroad"] and not info["crashed"], info
    assert env.ep.ego.lane_index[:2] == ("ex", "exs"), env.ep.ego.lane_index


def _drift_plan(obs) -> np.ndarray:
    """Constant velocity, edging 1 m to the left over 4 s (the expert's label then differs from it)."""
    plan = cv_plan(obs)
    plan[:, 1] = -np.linspace(0.125, 1.0, 8)
    return plan


def test_expert_labels_only_when_asked_and_the_episode_is_unchanged():
    """Issue 11 (DAgger): ``expert_labels=True`` adds ``info["expert_plan"]`` ((8, 3) float32, the
    ego frame of the observation returned with it) at reset and every step, and changes nothing else:
    the same observations, rewards, ends, other info and RNG states as the same episode without it."""
    import random

    def episode(labels: bool):
        np.random.seed(0)
        random.seed(0)
        env = PlanningEnv(family="merge", horizon_s=3.0, expert_labels=labels)
        obs, info = env.reset(seed=SEED)
        steps = [(obs, 0.0, False, False, info)]
        while True:
            if labels:  # the label is the plan of the current state, in its frame: the same as asking now
                np.testing.assert_array_equal(info["expert_plan"], env.expert_plan())
            obs, r, term, trunc, info = env.step(_drift_plan(obs))
            steps.append((obs, r, term, trunc, info))
            if term or trunc:
                break
        rngs = (
            np.random.get_state()[1].copy(),
            random.getstate(),
            env.np_random.bit_generator.state,
            env.ep.road.np_random.bit_generator.state,
        )
        return steps, rngs

    plain, rng_plain = episode(False)
    labelled, rng_labelled = episode(True)
    assert len(plain) == len(labelled) >= 4
    for (o0, r0, t0, u0, i0), (o1, r1, t1, u1, i1) in zip(plain, labelled):
        assert "expert_plan" not in i0
        plan = i1.pop("expert_plan")
        assert plan.shape == (8, 3) and plan.dtype == np.float32 and np.isfinite(plan).all()
        assert (r0, t0, u0) == (r1, t1, u1) and i0 == i1
        assert o0.keys() == o1.keys() and "expert_plan" not in o1
        for k in o0:
            np.testing.assert_array_equal(o0[k], o1[k], err_msg=k)
    np.testing.assert_array_equal(rng_plain[0], rng_labelled[0])
    assert rng_plain[1:] == rng_labelled[1:]


def test_expert_label_is_in_the_frame_of_the_returned_observation():
    """Driving the labels themselves (log replay): each step lands on the label's first pose, so the
    label of the returned observation is in that observation's ego frame (a frame one step stale
    would be ~speed·0.5 m off); in the ego frame the expert drives forwards (+x) along its lane."""
    from coworld_rl.frames import world_to_ego_poses

    env = small_env(horizon_s=2.5, expert_labels=True)
    obs, info = env.reset(seed=SEED)
    for _ in range(4):
        plan = info["expert_plan"]
        speed = float(np.hypot(*obs["velocity"]))
        assert abs(plan[0, 0] - 0.5 * speed) < 2.0 and np.abs(plan[:, 1]).max() < 1.0 and np.abs(plan[:, 2]).max() < 0.1
        origin = env.live.log.pose[env.k, 0].copy()
        obs, _, term, trunc, info = env.step(plan)
        got = world_to_ego_poses(env.live.log.pose[env.k, 0], origin)
        assert np.hypot(*(got[:2] - plan[0, :2])) < 0.5, (got, plan[0])
        assert not term


# ----------------------------------------------------------------------------------- controller
def _arc_plan(radius: float, speed: float, straight_s: float, length: float = 5.0) -> np.ndarray:
    """Centre poses at 0.5 ... 4 s of a rear axle that drives ``straight_s`` seconds straight,
    then on a circle of ``radius`` (heading = the rear axle's path tangent, as a bicycle's)."""
    out = []
    for t in np.arange(1, 9) * 0.5:
        s = speed * t
        if t <= straight_s:
            x, y, h = s, 0.0, 0.0
        else:
            th = (s - speed * straight_s) / radius
            x, y, h = speed * straight_s + radius * np.sin(th), radius * (1 - np.cos(th)), th
        out.append((x - length / 2 + length / 2 * np.cos(h), y + length / 2 * np.sin(h), h))
    return np.array(out)


def test_feedforward_controller_follows_a_curve_entry_the_navsim_lqr_lags_on():
    """Entering a 12 m circle after 0.3 s straight (a roundabout ring): NAVSIM's LQR drifts >1.5 m
    off the reference within 2 s; the feed-forward law stays within 0.5 m over the whole 4 s."""
    from coworld_rl.rewards.loop_reference import reference

    plan = _arc_plan(12.0, 8.0, 0.3)
    ref = reference(plan, 2.5)
    init = dict(vx=8.0, ax=0.0, steering=0.0, yaw_rate=0.0)
    err = {}
    for ctl in ("navsim-lqr", "feedforward"):
        st = track(plan, init, 5.0, controller=ctl)
        dx, dy = st["x"] - ref[:, 0], st["y"] - ref[:, 1]
        err[ctl] = np.abs(-dx * np.sin(ref[:, 2]) + dy * np.cos(ref[:, 2]))
    assert err["navsim-lqr"].max() > 1.5 and err["feedforward"].max() < 0.5, err
    with pytest.raises(ValueError, match="controller"):
        track(plan, init, 5.0, controller="pid")
    with pytest.raises(ValueError, match="PlanningConfig.controller"):
        PlanningEnv(controller="pid")


# ----------------------------------------------------------------------------------- traffic modes
def _drive(driver: str, reactive: bool, seed: int = 7, horizon_s: float = 8.0, **kw) -> tuple[PlanningEnv, dict]:
    env = PlanningEnv(family="highway", variant="braking_leader", horizon_s=horizon_s, reactive=reactive, **kw)
    obs, info = env.reset(seed=seed)
    while True:
        plan = {"cv": lambda: cv_plan(obs), "logged": env.logged_plan, "expert": env.expert_plan}[driver]()
        obs, _, term, trunc, info = env.step(plan)
        if term or trunc:
            return env, info


def _agents(env: PlanningEnv, k: int) -> np.ndarray:
    return np.nan_to_num(env.live.log.pose[: k + 1, 1:], nan=-1e9)


def test_non_reactive_traffic_is_the_same_whatever_the_ego_does():
    """Seed 7's leader brakes: constant velocity runs into it, log replay does not; with
    reactive=False the agents' states are the same tick for tick under both, and equal to the
    expert's own episode (ego_driver="expert", which reactive does not change)."""
    cv, cv_info = _drive("cv", reactive=False)
    lr, lr_info = _drive("logged", reactive=False)
    log, _ = _drive("cv", reactive=False, ego_driver="expert")
    log_r, _ = _drive("cv", reactive=True, ego_driver="expert")
    assert cv_info["crashed"] and cv_info["at_fault"] and not lr_info["crashed"]
    k = cv.k
    assert np.array_equal(_agents(cv, k), _agents(lr, k)) and np.array_equal(_agents(lr, k), _agents(log, k))
    assert np.array_equal(log.live.log.pose[: log.k + 1], log_r.live.log.pose[: log_r.k + 1], equal_nan=True)
    assert not np.allclose(cv.live.log.pose[k, 0], lr.live.log.pose[k, 0])  # the egos did differ
    # reactive traffic does react: constant velocity's crash changes the agents' states
    cv_r, cv_r_info = _drive("cv", reactive=True)
    assert cv_r_info["crashed"] and not np.array_equal(_agents(cv_r, cv_r.k), _agents(log, cv_r.k))


def test_log_replay_in_non_reactive_traffic_reproduces_its_logged_episode():
    """The tracked logged plan keeps the ego within 1 m of the logged expert at every tick, to the
    same end (here the horizon, no collision, on the road)."""
    lr, info = _drive("logged", reactive=False, horizon_s=8.0)
    log, log_info = _drive("cv", reactive=False, horizon_s=8.0, ego_driver="expert")
    assert lr.k == log.k and not info["crashed"] and not info["offroad"] and not log_info["crashed"]
    dev = np.hypot(*(lr.live.log.pose[: lr.k + 1, 0, :2] - log.live.log.pose[: log.k + 1, 0, :2]).T)
    assert dev.max() < 1.0, dev.max()
    assert np.allclose(lr.logged_plan(), lr.logged_plan())  # the log is simulated once and reused


def test_reactive_default_is_unchanged():
    """reactive=True (the default) with the NAVSIM LQR controller gives the values 7993127 gave
    (before the traffic modes and the feed-forward controller existed)."""
    pinned = {
        ("highway", "cut_in", 123, "cv", 8): (
            5.1248110381694945,
            [426.92383340902194, 4.0, 0.0],
            5751.718337826402,
            321285.81943068246,
        ),
        ("roundabout", "left", 321, "expert", 6): (
            4.622389219878498,
            [2.049804437958369, 44.40372466799623, -1.5588711295866022],
            15.299755723822614,
            685.9544112687094,
        ),
    }
    for (family, variant, seed, driver, n), (ret, ego, agents_now, agents_all) in pinned.items():
        env = PlanningEnv(family=family, variant=variant, controller="navsim-lqr")
        obs, _ = env.reset(seed=seed)
        rewards = []
        for _ in range(n):
            obs, r, term, trunc, _ = env.step(cv_plan(obs) if driver == "cv" else env.expert_plan())
            rewards.append(r)
            if term or trunc:  # constant velocity reaches the cut-in car at the 8th step
                break
        assert len(rewards) == n
        pose = env.live.log.pose
        np.testing.assert_allclose(sum(rewards), ret, rtol=0, atol=1e-9)
        np.testing.assert_allclose(pose[env.k, 0], ego, rtol=0, atol=1e-9)
        np.testing.assert_allclose(np.nansum(pose[env.k, 1:]), agents_now, rtol=1e-12)
        np.testing.assert_allclose(np.nansum(pose[: env.k + 1, 1:]), agents_all, rtol=1e-12)


def test_feedforward_controller_is_stable_and_comfortable_at_highway_speed():
    """A 4 m lane change in 3 s at 8, 15, 25 and 35 m/s: the feed-forward law keeps within 0.35 m of
    the reference and passes the comfort bounds (its feedback distance grows with the speed)."""
    from coworld_rl.rewards.loop_reference import reference

    for v in (8.0, 15.0, 25.0, 35.0):
        t = np.arange(1, 9) * 0.5
        u = np.clip(t / 3.0, 0, 1)
        y = 4.0 * u * u * (3 - 2 * u)
        plan = np.stack([v * t, y, np.arctan(np.gradient(y, v * t))], -1)
        st = track(plan, dict(vx=v, ax=0.0, steering=0.0, yaw_rate=0.0), 5.0, controller="feedforward")
        ref = reference(plan, 2.5)
        dx, dy = st["x"] - ref[:, 0], st["y"] - ref[:, 1]
        assert np.abs(-dx * np.sin(ref[:, 2]) + dy * np.cos(ref[:, 2])).max() < 0.35, v
        assert comfort(st["ax"], st["heading"]) == 1.0, v
