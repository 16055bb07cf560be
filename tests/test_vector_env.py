"""Batched PlanningEnv through gymnasium, TorchRL and SB3: each ecosystem's checker, and a batched
run that equals N serial runs episode by episode (same seeds, same actions, bit-identical)."""

from __future__ import annotations

import numpy as np
import pytest

from coworld_rl.envs.planning import PlanningEnv
from coworld_rl.envs.vector import make_vec

SEED = 10_000_000
KW = {"family": "highway", "variant": "braking_leader", "horizon_s": 1.5}
N, STEPS = 3, 5


def cv_plan(velocity: np.ndarray) -> np.ndarray:
    """(..., 2) velocity -> (..., 8, 3) constant-velocity plans (nudged per env, so actions differ)."""
    v = np.hypot(velocity[..., 0], velocity[..., 1])[..., None]
    plan = np.zeros((*v.shape[:-1], 8, 3), np.float32)
    plan[..., 0] = v * np.arange(1, 9) * 0.5
    return plan


def serial(seed: int, steps: int) -> list[tuple]:
    """One sub-env's lockstep sequence run alone: (obs, reward, terminated, truncated) per step, the
    next episode's first observation after an episode ends (SAME_STEP autoreset)."""
    env = PlanningEnv(**KW)
    obs, _ = env.reset(seed=seed)
    out = [(obs, 0.0, False, False)]
    for _ in range(steps):
        obs, r, term, trunc, _ = env.step(cv_plan(obs["velocity"]))
        final = obs
        if term or trunc:
            obs, _ = env.reset()
        out.append((obs, r, term, trunc, final))
    return out


def same_obs(a: dict, b: dict, i: int | None = None) -> bool:
    return all(np.array_equal(a[k] if i is None else a[k][i], b[k]) for k in b)


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_make_vec_equals_serial_runs(mode):
    envs = make_vec(N, mode, **KW)
    try:
        obs, _ = envs.reset(seed=SEED)
        got = [[(obs, 0.0, False, False)] for _ in range(N)]
        for _ in range(STEPS):
            obs, r, term, trunc, info = envs.step(cv_plan(obs["velocity"]))
            for i in range(N):
                final = info["final_obs"][i] if (term[i] or trunc[i]) else None
                got[i].append((obs, r[i], term[i], trunc[i], final))
    finally:
        envs.close()
    ended = 0
    for i in range(N):
        ref = serial(SEED + i, STEPS)
        assert same_obs(got[i][0][0], ref[0][0], i)
        for g, s in zip(got[i][1:], ref[1:]):
            assert same_obs(g[0], s[0], i) and g[1] == s[1] and g[2] == s[2] and g[3] == s[3]
            if g[4] is not None:  # the episode's last observation, kept by the autoreset
                ended += 1
                assert same_obs(g[4], s[4])
    assert ended >= N  # every sub-env ended an episode and started the next within STEPS


def test_vector_env_spaces_batch_the_single_env():
    envs = make_vec(2, **KW)
    try:
        single = PlanningEnv(**KW)
        assert envs.single_observation_space == single.observation_space
        assert envs.single_action_space == single.action_space
        assert envs.action_space.shape == (2, 8, 3) and envs.observation_space["frames"].shape[0] == 2
        obs, _ = envs.reset(seed=SEED)
        assert envs.observation_space.contains(obs)
    finally:
        envs.close()
    with pytest.raises(ValueError, match="num_envs"):
        make_vec(0)


def _cv_policy(td):
    td["action"] = __import__("torch").from_numpy(cv_plan(td["velocity"].numpy()))
    return td


def test_torchrl_batched_env_passes_check_env_specs_and_equals_serial_rollouts():
    import torch
    from torchrl.envs.utils import check_env_specs

    from coworld_rl.rl.closed_loop import make_env

    kw = '{"horizon_s": 1.5}'
    env = make_env("coworld/Planning-v0", kw, 0, ("highway",), num_envs=N)
    assert env.batch_size == (N,)
    check_env_specs(env)
    env.set_seed(3)
    batched = env.rollout(STEPS, _cv_policy, break_when_any_done=False)  # [N, STEPS]
    assert batched["next", "done"].any()  # episodes ended and sub-envs were reset mid-rollout
    for i in range(N):
        one = make_env("coworld/Planning-v0", kw, 0, ("highway",))
        one.set_seed(3 + i)
        ref = one.rollout(STEPS, _cv_policy, break_when_any_done=False)
        row = batched[i]
        for key in ("frames", "history", "velocity", "action", ("next", "reward"), ("next", "done"), ("next", "r_ttc")):
            assert torch.equal(row[key], ref[key]), (i, key)


def test_sb3_vec_env_equals_serial_runs_and_trains(tmp_path):
    from stable_baselines3.common.env_checker import check_env

    from coworld_rl.baselines import sb3

    cfg = sb3.SB3Config(families=("highway",), horizon_s=1.0, n_envs=2, seed=5, out=tmp_path, progress=False)
    check_env(sb3.SB3PlanningEnv(cfg.families, cfg.train_seeds, horizon_s=1.0), warn=True)
    venv = sb3.make_vec_env(cfg)
    rng = np.random.default_rng(0)
    actions = rng.uniform(-0.3, 0.3, (STEPS, 2, 24)).astype(np.float32)
    obs = venv.reset()
    got = [[] for _ in range(2)]
    for a in actions:
        obs, r, done, infos = venv.step(a)
        for i in range(2):
            got[i].append((obs["state"][i].copy(), r[i], done[i], infos[i].get("terminal_observation")))
    venv.close()
    assert any(d for g in got for _, _, d, _ in g)
    for i in range(2):
        env = sb3.SB3PlanningEnv(cfg.families, cfg.train_seeds, horizon_s=1.0)
        o, _ = env.reset(seed=cfg.seed + i)
        for (state, r, done, terminal), a in zip(got[i], actions[:, i]):
            o, r_ref, term, trunc, _ = env.step(a)
            assert r == np.float32(r_ref) and done == (term or trunc)
            if done:
                assert np.array_equal(terminal["state"], o["state"])
                o, _ = env.reset()
            assert np.array_equal(state, o["state"])
    # baseline sb3 trains on the VecEnv: PPO's rollout is n_steps x n_envs env steps
    ckpt = sb3.train(cfg.__class__(**{**cfg.__dict__, "steps": 8, "n_steps": 4, "batch_size": 4}))
    assert (ckpt / "model.safetensors").is_file()


def test_closed_loop_rl_collects_from_a_batched_env(tmp_path, monkeypatch):
    """rl --mode closed-loop with num_envs = 2: the collector's rollout is [2, T] and the loop runs."""
    import dataclasses
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_closed_loop_rl import _cl_cfg, _rows
    from test_stage3 import train_fake_stage3

    from coworld_rl.rl.closed_loop import run
    from coworld_rl.testing import synthetic_scenes

    train = synthetic_scenes(16, seed=1, image_size=16)
    test = [s.replace(split="test") for s in synthetic_scenes(4, seed=2, image_size=16)]
    train_fake_stage3(tmp_path, monkeypatch, train, test, steps=2)
    cfg = dataclasses.replace(_cl_cfg(tmp_path / "runs" / "stage3", tmp_path / "a", 2), num_envs=2)
    assert run(cfg)["iterations"] == 2
    rows = [r for r in _rows(tmp_path / "a" / "rl-closed") if "rollout/step_reward" in r]
    assert len(rows) == 2 and all(0 <= r["rollout/step_reward"] <= 1 for r in rows)
