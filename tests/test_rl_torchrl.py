"""The scene-replay env (TorchRL + Gymnasium) and the chain policy under a TorchRL collector."""

from __future__ import annotations

import pytest
import torch

from coworld_rl.testing import synthetic_scenes


@pytest.fixture(scope="module")
def scenes():
    from coworld_rl.rewards import metric_cache

    return metric_cache(synthetic_scenes(6, seed=3))


def _features(n):
    import sys

    sys.path.insert(0, str(__import__("pathlib").Path(__file__).parent))
    from test_hmef import fake_features

    return fake_features(n, seed=1)


def test_replay_env_specs_rewards_and_groups(scenes):
    from torchrl.envs.utils import check_env_specs

    from coworld_rl.envs.replay import REWARD_KEYS, SceneReplayEnv

    feats = _features(len(scenes))
    env = SceneReplayEnv(scenes, group_size=3, scenes_per_reset=2, features=feats.tensors(), seed=0)
    check_env_specs(env)
    td = env.reset()
    assert td.batch_size == (6,) and td["features", "ctx"].shape[0] == 6
    idx = td["scene_index"]
    assert torch.equal(idx[0::3], idx[1::3]) and idx[0] != idx[3]  # rows b·G … b·G+G−1 share scene b
    torch.testing.assert_close(td["features", "jepa"], feats.jepa[idx])
    plans = torch.stack([torch.from_numpy(scenes[i].future).float() for i in idx.tolist()])
    plans[1, :, 1] += 8.0  # the second sample of scene 0 leaves the road
    td["action"] = plans
    out = env.step(td)["next"]
    assert out["done"].all() and out["terminated"].all() and not out["truncated"].any()
    assert set(REWARD_KEYS) <= set(out["metrics"].keys())
    torch.testing.assert_close(out["reward"], out["metrics", "pdms"])  # default reward = PDMS
    assert float(out["metrics", "dac"][1]) == 0 and float(out["reward"][1]) == 0 and float(out["reward"][0]) > 0.5
    # draws are reproducible from the env's generator state
    state = env.get_rng_state()
    a = env.reset()["scene_index"]
    env.set_rng_state(state)
    assert torch.equal(env.reset()["scene_index"], a)


def test_gymnasium_scene_replay(scenes):
    import gymnasium

    import coworld_rl.envs  # noqa: F401  (registers the ids)

    env = gymnasium.make("coworld/SceneReplay-v0", scenes=scenes)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and "future" not in dir(info["observation"])
    scene = scenes[info["scene_index"]]
    obs, reward, terminated, truncated, info = env.step(scene.future.astype("float32"))
    assert terminated and not truncated and reward == pytest.approx(info["rewards"]["pdms"]) and reward > 0.5
    assert set(info["rewards"]) >= {"nc", "dac", "ep", "ttc", "comfort"}


def test_chain_actor_under_sync_collector(scenes):
    import sys
    from pathlib import Path

    from torchrl.envs.utils import check_env_specs

    sys.path.insert(0, str(Path(__file__).parent))
    from test_hmef import make_model

    from coworld_rl.envs.replay import SceneReplayEnv
    from coworld_rl.models.hmef import HMEFPlanner
    from coworld_rl.rl.policy import ChainActor, FlowSDEPolicy, SDEConfig, make_collector

    feats = _features(len(scenes))
    policy = FlowSDEPolicy(HMEFPlanner(make_model(feats, dropout=0.1), steps=4), SDEConfig(steps=4, noise_level=0.3))
    actor = ChainActor(policy, torch.Generator().manual_seed(0))
    env = SceneReplayEnv(scenes, group_size=2, scenes_per_reset=3, features=feats.tensors(), seed=1)
    check_env_specs(env)
    collector = make_collector(env, actor, frames_per_batch=6, total_frames=12, reset_at_each_iter=True)
    batches = [b.reshape(-1) for b in collector]
    collector.shutdown()
    assert len(batches) == 2
    b = batches[0]
    assert b["action"].shape == (6, 8, 3) and b["action_log_prob"].shape == (6, 4) and b["chain"].shape == (6, 5, 8, 3)
    assert torch.isfinite(b["next", "reward"]).all() and b["next", "done"].all()
    # the action is the denormalised end of the chain
    torch.testing.assert_close(policy.actor.normalizer.denormalize(b["chain"][:, -1]), b["action"])
