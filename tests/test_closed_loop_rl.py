"""Closed-loop PPO over the HMEF chain: GAE by hand, ratio 1 before any update, one iteration end to
end on a tiny stand-in env with fake frozen models, and an exact resume."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from tensordict import TensorDict
from test_hmef import fake_features, make_model

from coworld_rl.models import hmef as H
from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig
from coworld_rl.rl.value import ClosedLoopPPOLoss, ValueHead, env_step_gae

TINY_ID = "cwtest/TinyPlanning-v0"


class TinyPlanningEnv(gym.Env):
    """Stand-in with PlanningEnv's interface: Dict observation, (8, 3) ego-frame plan as action.

    The ego drives along a straight lane at the plan's first-pose speed; reward = staying near the
    centreline (1 − |y|/4, clipped) — it terminates beyond |y| > 4 m and truncates after 6 steps.
    ``expert_labels=True`` adds PlanningEnv's DAgger label ``info["expert_plan"]``: 10 m/s, back on
    the centreline (ego frame: y = −y_now at every pose).
    """

    metadata = {"render_modes": []}

    def __init__(self, horizon: int = 6, expert_labels: bool = False):
        self.horizon, self.expert_labels = horizon, expert_labels
        self.observation_space = spaces.Dict(
            {
                "history_frames": spaces.Box(0, 255, (4, 3, 16, 16), np.uint8),
                "history": spaces.Box(-np.inf, np.inf, (4, 3), np.float32),
                "velocity": spaces.Box(-np.inf, np.inf, (2,), np.float32),
                "acceleration": spaces.Box(-np.inf, np.inf, (2,), np.float32),
                "command": spaces.Discrete(4),
            }
        )
        self.action_space = spaces.Box(-200.0, 200.0, (8, 3), np.float32)

    def _obs(self):
        frames = np.full((4, 3, 16, 16), int(np.clip(100 + 20 * self.y, 0, 255)), np.uint8)
        hist = np.stack([np.arange(-3, 1) * 0.5 * self.v, np.full(4, self.y), np.zeros(4)], -1).astype(np.float32)
        return {
            "history_frames": frames,
            "history": hist,
            "velocity": np.array([self.v, 0.0], np.float32),
            "acceleration": np.zeros(2, np.float32),
            "command": 1,
        }

    def _info(self, info: dict) -> dict:
        if self.expert_labels:
            plan = np.zeros((8, 3), np.float32)
            plan[:, 0], plan[:, 1] = 5.0 * np.arange(1, 9), -self.y
            info["expert_plan"] = plan
        return info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.y, self.v = 0, float(self.np_random.uniform(-1, 1)), float(self.np_random.uniform(5, 15))
        return self._obs(), self._info({})

    def step(self, action):
        a = np.asarray(action, np.float32)
        self.t += 1
        self.y += float(np.clip(a[0, 1], -3, 3))
        self.v = float(np.clip(a[0, 0] / 0.5, 0, 30))
        reward = float(np.clip(1 - abs(self.y) / 4, 0, 1))
        terminated = abs(self.y) > 4
        return self._obs(), reward, terminated, self.t >= self.horizon, self._info({"rewards": {"centre": reward}})


if TINY_ID not in gym.registry:
    gym.register(TINY_ID, entry_point=TinyPlanningEnv)


# ----------------------------------------------------------------------------------- GAE
def test_gae_over_a_tiny_rollout_matches_a_hand_computation():
    v = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    v_next = torch.tensor([2.0, 9.0, 4.0, 7.0, 6.0])
    r = torch.tensor([1.0, 0.5, 1.0, 0.0, 2.0])
    # step 1 ends by termination (no bootstrap), step 3 by truncation (bootstrap from V(s_4') = 7)
    term = torch.tensor([False, True, False, False, False])
    done = torch.tensor([False, True, False, True, False])
    td = TensorDict(
        {
            "state_value": v[:, None],
            "next": {
                "state_value": v_next[:, None],
                "reward": r[:, None],
                "done": done[:, None],
                "terminated": term[:, None],
            },
        },
        [5],
    )
    g, lam = 0.9, 0.8
    env_step_gae(td, g, lam)
    delta = [1 + g * 2 - 1, 0.5 - 2, 1 + g * 4 - 3, 0 + g * 7 - 4, 2 + g * 6 - 5]
    a4 = delta[4]
    a3 = delta[3]  # done: the recursion stops here
    a2 = delta[2] + g * lam * a3
    a1 = delta[1]
    a0 = delta[0] + g * lam * a1
    expected = torch.tensor([a0, a1, a2, a3, a4])
    torch.testing.assert_close(td["advantage"].squeeze(-1), expected)
    torch.testing.assert_close(td["value_target"].squeeze(-1), expected + v)


# ----------------------------------------------------------------------------------- loss
def test_first_minibatch_ratio_is_one_and_the_denoising_spread_is_dppo():
    feats = fake_features(6)
    planner = H.HMEFPlanner(make_model(feats), steps=4)
    policy = FlowSDEPolicy(planner, SDEConfig(steps=4, noise_level=0.3))
    critic = ValueHead(policy.actor.dims)
    loss = ClosedLoopPPOLoss(policy, critic, clip_epsilon=0.2, kl_coef=0.1, gamma_denoise=0.5, vf_coef=0.5)
    _, chain, lp = policy.sample(feats, 1, generator=torch.Generator().manual_seed(0))
    adv = torch.tensor([1.0, -1.0, 0.5, 2.0, -0.3, 0.0])
    target = torch.linspace(-1, 1, 6)
    td = TensorDict(
        {
            "chain": chain[:, 0],
            "action_log_prob": lp[:, 0],
            "advantage": adv,
            "value_target": target,
            "state_value": torch.zeros(6),
            "features": TensorDict(feats.tensors(), [6]),
        },
        [6],
    )
    out = loss(td)
    assert float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-4) and float(out["clip_fraction"]) == 0
    assert float(out["ratio_max"]) == pytest.approx(1.0, abs=1e-3)
    # ρ = 1: the surrogate is the advantage spread over the K = 4 steps as A·γ_d^{K−1−k}
    spread = adv[:, None] * torch.tensor([0.125, 0.25, 0.5, 1.0])
    assert float(out["loss_policy"].detach()) == pytest.approx(float(-spread.mean()), abs=1e-4)
    assert float(out["loss_kl"].detach()) == pytest.approx(0.0, abs=1e-8)
    with torch.no_grad():
        v = critic(feats)
    assert float(out["loss_value"].detach()) == pytest.approx(float(0.25 * ((v - target) ** 2).mean()), rel=1e-4)
    (out["loss_policy"] + out["loss_value"]).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.actor.parameters())
    assert all(p.grad is not None for p in critic.parameters())
    assert all(p.grad is None for p in policy.base.parameters())


def test_dagger_term_trains_only_the_actor_and_falls_on_a_fixed_batch():
    """Issue 11: dagger_coef > 0 adds loss_dagger (the Stage 3 loss on the expert's plans); its
    gradient reaches the actor only (not the critic, not the frozen base), and AdamW steps on it
    lower it on a fixed batch (same τ / noise draw each time)."""
    feats = fake_features(6)
    planner = H.HMEFPlanner(make_model(feats), steps=4)
    policy = FlowSDEPolicy(planner, SDEConfig(steps=4, noise_level=0.3))
    critic = ValueHead(policy.actor.dims)
    _, chain, lp = policy.sample(feats, 1, generator=torch.Generator().manual_seed(0))
    t = torch.arange(1, 9, dtype=torch.float32)
    expert = torch.stack(
        [
            torch.stack([v * 0.5 * t, torch.full((8,), y), torch.zeros(8)], -1)
            for v, y in zip(torch.linspace(4, 14, 6), torch.linspace(-1, 1, 6))
        ]
    )
    td = TensorDict(
        {
            "chain": chain[:, 0],
            "action_log_prob": lp[:, 0],
            "advantage": torch.randn(6),
            "value_target": torch.randn(6),
            "state_value": torch.zeros(6),
            "features": TensorDict(feats.tensors(), [6]),
            "expert_plan": expert,
        },
        [6],
    )
    off = ClosedLoopPPOLoss(policy, critic)(td)
    assert "loss_dagger" not in off.keys()
    loss = ClosedLoopPPOLoss(policy, critic, dagger_coef=0.5)
    torch.manual_seed(0)
    out = loss(td)
    assert {"loss_dagger", "dagger_bc", "dagger_fused_mse", "loss_policy", "loss_value"} <= set(out.keys())
    assert float(out["loss_dagger"].detach()) == pytest.approx(0.5 * float(out["dagger_bc"]), rel=1e-5)
    out["loss_dagger"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.actor.parameters())
    assert all(p.grad is None for p in critic.parameters())
    assert all(p.grad is None for p in policy.base.parameters())
    with pytest.raises(KeyError, match="expert_plan"):
        loss(td.exclude("expert_plan"))

    opt = torch.optim.AdamW([p for p in policy.actor.parameters() if p.requires_grad], lr=3e-3, weight_decay=0.0)

    def dagger() -> torch.Tensor:
        torch.manual_seed(1)
        return loss.dagger_terms(td)["loss_dagger"]

    first = float(dagger().detach())
    for _ in range(15):
        opt.zero_grad(set_to_none=True)
        dagger().backward()
        opt.step()
    last = float(dagger().detach())
    assert last < 0.7 * first, (first, last)


# ----------------------------------------------------------------------------------- the loop
@pytest.fixture()
def stage3_ckpt(tmp_path, monkeypatch):
    from test_stage3 import train_fake_stage3

    from coworld_rl.testing import synthetic_scenes

    train = synthetic_scenes(16, seed=1, image_size=16)
    test = [s.replace(split="test") for s in synthetic_scenes(4, seed=2, image_size=16)]
    train_fake_stage3(tmp_path, monkeypatch, train, test, steps=2)
    return tmp_path / "runs" / "stage3"


def _cl_cfg(start, out, iters):
    from coworld_rl.rl.closed_loop import ClosedLoopConfig, PPOConfig

    return ClosedLoopConfig(
        start=start,
        out=out,
        env_id=TINY_ID,
        workers=0,
        iterations=iters,
        frames_per_batch=8,
        sde=SDEConfig(steps=3),
        ppo=PPOConfig(epochs=1, minibatch=4, critic_warmup=1, lr=1e-3),
        feature_batch=4,
        threads=1,
        seed=3,
    )


def _rows(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_closed_loop_iterations_run_resume_exactly_and_load(stage3_ckpt, tmp_path):
    from coworld_rl.checkpoint import load_checkpoint
    from coworld_rl.models.registry import planner_from_checkpoint
    from coworld_rl.rl.closed_loop import chain_actor, make_env, observation_batch, run

    straight = run(_cl_cfg(stage3_ckpt, tmp_path / "a", 2))
    assert straight["iterations"] == 2
    rows = _rows(tmp_path / "a" / "rl-closed")
    assert [r["step"] for r in rows if "rollout/step_reward" in r] == [1, 2]
    assert 0 <= rows[0]["rollout/step_reward"] <= 1
    assert "train/loss_value" in rows[0] and "train/loss_policy" in rows[-1] and "train/approx_kl" in rows[-1]

    run(_cl_cfg(stage3_ckpt, tmp_path / "b", 1))
    run(_cl_cfg(stage3_ckpt, tmp_path / "b", 2))  # resumes at iteration 1
    rows_b = _rows(tmp_path / "b" / "rl-closed")
    assert [r["step"] for r in rows_b if "rollout/step_reward" in r] == [1, 2]
    a = load_checkpoint(tmp_path / "a" / "rl-closed" / "checkpoint", stage="rl-closed")
    b = load_checkpoint(tmp_path / "b" / "rl-closed" / "checkpoint", stage="rl-closed")
    assert a.meta["step"] == b.meta["step"] == 2
    for k, v in a.state_dict.items():
        torch.testing.assert_close(b.state_dict[k], v, msg=f"resumed weights differ at {k}")
    s3 = load_checkpoint(stage3_ckpt / "checkpoint", stage="stage3")
    moved = [
        k
        for k in s3.state_dict
        if torch.any(s3.state_dict[k] != a.state_dict.get(f"actor.{k.removeprefix('hmef.')}", s3.state_dict[k]))
    ]
    assert moved, "closed-loop RL did not change the actor"

    planner = planner_from_checkpoint(tmp_path / "a" / "rl-closed")
    env = make_env(TINY_ID, "{}")
    td = env.reset()
    batch = observation_batch(td.select(*[k for k in env.observation_spec.keys() if isinstance(k, str)]).unsqueeze(0))
    plan, _ = planner.sample(batch, generator=torch.Generator().manual_seed(0), return_chain=False)
    assert plan.shape == (1, 8, 3) and torch.isfinite(plan).all()
    # the collector's policy writes the chain and its per-step log-probs for one unbatched env step
    actor = chain_actor(FlowSDEPolicy(planner, SDEConfig(steps=3)))
    out = actor(td)
    assert out["action"].shape == (8, 3) and out["chain"].shape == (4, 8, 3) and out["action_log_prob"].shape == (3,)
    # the job's own before/after evaluation in the live PlanningEnv, with an env horizon_s in env_kwargs
    # (the tiny preset passes '{"horizon_s": 10}'; it once reached the evaluation twice and crashed)
    import dataclasses

    from coworld_rl.rl.closed_loop import closed_loop_eval

    ecfg = dataclasses.replace(
        _cl_cfg(stage3_ckpt, tmp_path / "a", 2), eval_episodes=1, families=("highway",), env_kwargs='{"horizon_s": 1.0}'
    )
    res = closed_loop_eval(stage3_ckpt, tmp_path / "a" / "rl-closed", ecfg)
    assert res["episodes_per_family"] == 1 and 0.0 <= res["before"]["score"] <= 1.0 and "score" in res["after"]
    assert (tmp_path / "a" / "rl-closed" / "closed_loop" / "closed_loop.md").is_file()


def test_rl_command_dispatches_closed_loop(capsys):
    from coworld_rl.rl.train import main

    with pytest.raises(SystemExit) as e:
        main(["--mode", "closed-loop", "--help"])
    assert e.value.code == 0 and "closed-loop" in capsys.readouterr().out
    from coworld_rl.rl.closed_loop import ClosedLoopConfig

    with pytest.raises(ValueError, match="env_kwargs"):
        ClosedLoopConfig(env_kwargs="[1]")


def test_training_env_carries_expert_labels_only_when_asked():
    """Issue 11: make_env(expert_labels=True) keeps info["expert_plan"] in the tensordict (root: the
    label of the root's observation; next: of the next one), for the live PlanningEnv and a stand-in
    env; without it no label is asked for or kept."""
    from coworld_rl.rl.closed_loop import LABEL_KEY, PLANNING_ID, make_env

    for env_id, kw, n in ((PLANNING_ID, '{"horizon_s": 1.0}', 2), (TINY_ID, "{}", 8)):
        plain = make_env(env_id, kw, 1, ("highway",))
        assert LABEL_KEY not in plain.reset().keys() and LABEL_KEY not in plain.observation_spec.keys()
        env = make_env(env_id, kw, 1, ("highway",), expert_labels=True)
        env.set_seed(0)
        ro = env.rollout(n, break_when_any_done=False)  # the stand-in's 8 steps cross a reset (horizon 6)
        assert ro[LABEL_KEY].shape == ro["next", LABEL_KEY].shape == (n, 8, 3)
        assert ro[LABEL_KEY].dtype == torch.float32 and torch.isfinite(ro[LABEL_KEY]).all()
        if not bool(ro["next", "done"][0]):  # the next row's root label is this row's next label
            torch.testing.assert_close(ro[1][LABEL_KEY], ro[0]["next", LABEL_KEY])
        if env_id == TINY_ID:  # the stand-in's label returns to the centreline from the observed y
            assert bool(ro["next", "done"].any())
            torch.testing.assert_close(ro[LABEL_KEY][:, :, 1], -ro["history"][:, -1:, 1].expand(n, 8))


def _cli_args(start, out, *extra):
    return [
        "--mode",
        "closed-loop",
        "--start",
        str(start),
        "--out",
        str(out),
        "--env-id",
        TINY_ID,
        "--env-kwargs",
        "{}",
        "--workers",
        "0",
        "--frames-per-batch",
        "8",
        "--sde.steps",
        "3",
        "--ppo.epochs",
        "1",
        "--ppo.minibatch",
        "4",
        "--ppo.critic-warmup",
        "1",
        "--ppo.lr",
        "1e-3",
        "--feature-batch",
        "4",
        "--threads",
        "1",
        "--seed",
        "3",
        "--eval-episodes",
        "0",
        *extra,
    ]  # the preset's val evaluation drives real episodes


def test_closed_loop_dagger_runs_from_the_command_line_and_resumes_exactly(stage3_ckpt, tmp_path, capsys):
    """Issue 11: ``--ppo.dagger-coef 0.5`` trains 2 iterations end to end (loss_dagger after the critic
    warm-up, rollout/dagger_ade logged), a run stopped after 1 resumes to the same weights, and a
    resume with another dagger_coef is refused."""
    from coworld_rl.checkpoint import load_checkpoint
    from coworld_rl.rl.train import main

    with pytest.raises(SystemExit) as e:
        main(["--mode", "closed-loop", "--help"])
    assert e.value.code == 0 and "--ppo.dagger-coef" in capsys.readouterr().out

    assert main(_cli_args(stage3_ckpt, tmp_path / "a", "--iterations", "2", "--ppo.dagger-coef", "0.5")) == 0
    rows = [r for r in _rows(tmp_path / "a" / "rl-closed") if "rollout/step_reward" in r]
    assert [r["step"] for r in rows] == [1, 2]
    assert "train/loss_dagger" not in rows[0] and rows[-1]["train/loss_dagger"] > 0  # iteration 1: critic only
    assert rows[-1]["train/dagger_bc"] == pytest.approx(2 * rows[-1]["train/loss_dagger"], rel=1e-5)
    assert all(r["rollout/dagger_ade"] > 0 for r in rows)

    assert main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "1", "--ppo.dagger-coef", "0.5")) == 0
    assert main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "2", "--ppo.dagger-coef", "0.5")) == 0
    a = load_checkpoint(tmp_path / "a" / "rl-closed" / "checkpoint", stage="rl-closed")
    b = load_checkpoint(tmp_path / "b" / "rl-closed" / "checkpoint", stage="rl-closed")
    assert a.meta["step"] == b.meta["step"] == 2
    for k, v in a.state_dict.items():
        torch.testing.assert_close(b.state_dict[k], v, rtol=0, atol=0, msg=f"resumed weights differ at {k}")
    rows_b = [r for r in _rows(tmp_path / "b" / "rl-closed") if "rollout/step_reward" in r]
    assert rows_b[-1]["train/loss_dagger"] == rows[-1]["train/loss_dagger"]
    with pytest.raises(SystemExit, match="dagger_coef"):
        main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "3", "--ppo.dagger-coef", "0.25"))


def test_closed_loop_dagger_labels_reach_the_loss_through_collector_workers(stage3_ckpt, tmp_path):
    """Issue 11: with ``--workers 1`` (TorchRL's MultiAsyncCollector, the env in a spawned process)
    the expert labels still come through the info reader into the DAgger term."""
    from coworld_rl.rl.train import main

    args = _cli_args(stage3_ckpt, tmp_path / "w", "--iterations", "2", "--ppo.dagger-coef", "0.5")
    args[args.index("--workers") + 1] = "1"
    args[args.index("--env-id") + 1] = f"test_closed_loop_rl:{TINY_ID}"  # the worker imports the stand-in env
    assert main(args) == 0
    rows = [r for r in _rows(tmp_path / "w" / "rl-closed") if "rollout/step_reward" in r]
    assert [r["step"] for r in rows] == [1, 2]
    assert rows[-1]["train/loss_dagger"] > 0 and all(r["rollout/dagger_ade"] > 0 for r in rows)


def test_dagger_replay_trains_on_every_labelled_state_and_resumes_with_them(stage3_ckpt, tmp_path):
    """``--ppo.dagger-replay 2``: after the critic warm-up each iteration adds 2 minibatches of the
    DAgger term on all states labelled so far (8, 16, 24 after iterations 1-3); a run killed after
    iteration 2 resumes with its aggregated states (one file per iteration) and ends on the same
    weights; a resume without one of the files is refused by name; without ``dagger_coef`` the
    option is refused."""
    from coworld_rl.checkpoint import CheckpointError, load_checkpoint
    from coworld_rl.rl.closed_loop import PPOConfig
    from coworld_rl.rl.train import main

    extra = ("--ppo.dagger-coef", "0.5", "--ppo.dagger-replay", "2", "--ppo.dagger-demos", "0")  # visited states only
    assert main(_cli_args(stage3_ckpt, tmp_path / "a", "--iterations", "3", *extra)) == 0
    rows = [r for r in _rows(tmp_path / "a" / "rl-closed") if "rollout/step_reward" in r]
    assert "replay/loss_dagger" not in rows[0]  # iteration 1 trains the critic only
    assert [r["replay/states"] for r in rows[1:]] == [16.0, 24.0]
    assert all(r["replay/dagger_bc"] > 0 for r in rows[1:])

    assert main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "2", *extra)) == 0
    assert main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "3", *extra)) == 0
    a = load_checkpoint(tmp_path / "a" / "rl-closed" / "checkpoint", stage="rl-closed")
    b = load_checkpoint(tmp_path / "b" / "rl-closed" / "checkpoint", stage="rl-closed")
    assert "replay" not in b.trainer_state()
    parts = sorted(p.name for p in (tmp_path / "b" / "rl-closed" / "dagger_replay").iterdir())
    assert parts == ["00001.safetensors", "00002.safetensors", "00003.safetensors"]
    for k, v in a.state_dict.items():
        torch.testing.assert_close(b.state_dict[k], v, rtol=0, atol=0, msg=f"resumed weights differ at {k}")
    with pytest.raises(ValueError, match="dagger_replay"):
        PPOConfig(dagger_replay=4)
    (tmp_path / "b" / "rl-closed" / "dagger_replay" / "00002.safetensors").unlink()  # a resume needs every part
    with pytest.raises(CheckpointError, match="00002.safetensors"):
        main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "4", *extra))


def test_dagger_demos_start_the_dataset_with_stage3_training_scenes_and_resume(stage3_ckpt, tmp_path):
    """``--ppo.dagger-demos 5``: D₀ holds 5 of Stage 3's 16 training scenes with their logged futures
    and Stage 3's cached features, ahead of the visited states (5 + 16, 5 + 24 after iterations 2, 3);
    a killed run rebuilds D₀ and ends on the same weights; more demos than scenes, or demos without
    the replay, are refused by name."""
    from coworld_rl.checkpoint import load_checkpoint
    from coworld_rl.data import load_scenes
    from coworld_rl.models.registry import planner_from_checkpoint
    from coworld_rl.pretrain.stage3 import stored_features
    from coworld_rl.rl.closed_loop import PPOConfig
    from coworld_rl.rl.dagger import LABEL_KEY, demonstrations
    from coworld_rl.rl.train import main

    planner = planner_from_checkpoint(stage3_ckpt, "cpu")
    d0 = demonstrations(stage3_ckpt, 5, planner, None, 4, "cpu", seed=3)
    scenes = load_scenes(json.loads((stage3_ckpt / "config.json").read_text())["stage3"]["data"], "train", "auto")
    cached = stored_features(stage3_ckpt, scenes, **planner.parents)
    assert d0.batch_size == torch.Size([5]) and cached is not None
    ids = [
        i
        for i in range(len(scenes))
        if any(torch.equal(d0[LABEL_KEY][j], torch.from_numpy(scenes[i].future).float()) for j in range(5))
    ]
    assert len(ids) == 5 and torch.equal(d0["features", "history"], cached.history[ids])

    extra = ("--ppo.dagger-coef", "0.5", "--ppo.dagger-replay", "2", "--ppo.dagger-demos", "5")
    assert main(_cli_args(stage3_ckpt, tmp_path / "a", "--iterations", "3", *extra)) == 0
    rows = [r for r in _rows(tmp_path / "a" / "rl-closed") if "rollout/step_reward" in r]
    assert [r["replay/states"] for r in rows[1:]] == [21.0, 29.0]
    assert main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "2", *extra)) == 0
    assert main(_cli_args(stage3_ckpt, tmp_path / "b", "--iterations", "3", *extra)) == 0
    a = load_checkpoint(tmp_path / "a" / "rl-closed" / "checkpoint", stage="rl-closed")
    b = load_checkpoint(tmp_path / "b" / "rl-closed" / "checkpoint", stage="rl-closed")
    for k, v in a.state_dict.items():
        torch.testing.assert_close(b.state_dict[k], v, rtol=0, atol=0, msg=f"resumed weights differ at {k}")
    assert demonstrations(stage3_ckpt, -1, planner, None, 4, "cpu", seed=3).batch_size == torch.Size([16])  # -1: all
    with pytest.raises(ValueError, match="only 16 scenes"):
        demonstrations(stage3_ckpt, 17, planner, None, 4, "cpu", seed=3)
    with pytest.raises(ValueError, match="dagger_demos must be >= 0 or -1"):
        PPOConfig(dagger_coef=0.5, dagger_replay=2, dagger_demos=-2)
    with pytest.raises(ValueError, match="dagger_demos = 4 needs dagger_replay"):
        PPOConfig(dagger_coef=0.5, dagger_demos=4)


def test_aggregate_pads_the_context_of_batches_with_different_lengths():
    """DAgger's dataset grows across batches whose context lengths differ (lanes, agents): the
    shorter context is padded with masked zeros and every label stays with its state."""
    from tensordict import TensorDict

    from coworld_rl.rl.dagger import LABEL_KEY, aggregate

    def batch(n, l_ctx, fill):
        f = {k: torch.full((n, 2, 4), fill) for k in ("sem", "geo", "dyn", "traj", "jepa", "geo_scene")}
        f.update(
            ctx=torch.full((n, l_ctx, 4), fill),
            ctx_mask=torch.ones(n, l_ctx, dtype=torch.bool),
            history=torch.zeros(n, 4, 3),
            velocity=torch.zeros(n, 2),
            acceleration=torch.zeros(n, 2),
            command=torch.zeros(n, dtype=torch.long),
        )
        return TensorDict(
            {
                "features": TensorDict(f, batch_size=[n]),
                LABEL_KEY: torch.full((n, 8, 3), fill),
                "advantage": torch.zeros(n),
            },
            batch_size=[n],
        )

    d = aggregate(aggregate(None, batch(3, 5, 1.0)), batch(2, 7, 2.0))
    assert d.batch_size == torch.Size([5]) and set(d.keys()) == {"features", LABEL_KEY}
    assert d["features", "ctx"].shape == (5, 7, 4) and d["features", "ctx_mask"].sum(1).tolist() == [5, 5, 5, 7, 7]
    assert (d["features", "ctx"][:3, 5:] == 0).all() and (d["features", "ctx"][:3, :5] == 1).all()
    assert d[LABEL_KEY][:, 0, 0].tolist() == [1.0, 1.0, 1.0, 2.0, 2.0]
    assert aggregate(d, batch(1, 4, 3.0))["features", "ctx_mask"][-1].sum() == 4
