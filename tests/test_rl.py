"""RL over the HMEF denoising chain: SDE maths, exact log-probs, GRPO loss, reward shaping, the loop."""

from __future__ import annotations

import json
import math

import pytest
import torch
from tensordict import TensorDict
from test_hmef import fake_features, make_model

from coworld_rl.models import hmef as H
from coworld_rl.rl.loss import ChainGRPOLoss, group_advantages, step_discount
from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig, gaussian_log_prob, sde_mean, sigma_grid, step_std


def _policy(noise_level=0.3, steps=5, b=3):
    feats = fake_features(b)
    planner = H.HMEFPlanner(make_model(feats), steps=steps)
    return FlowSDEPolicy(planner, SDEConfig(steps=steps, noise_level=noise_level)), feats


def test_step_std_schedule_matches_flow_grpo():
    sig = sigma_grid(10)
    assert sig[0] == 1 and sig[-1] == 0
    s = step_std(sig, 0.7)
    std_dev = s * torch.sqrt(sig[:-1] - sig[1:])
    # rl_diffusion_report §10.2: per-step std a·[1.00, 0.95, 0.63, 0.48, 0.39, 0.32, 0.26, 0.21, 0.16, 0.105]
    expected = 0.7 * torch.tensor([1.00, 0.95, 0.63, 0.48, 0.39, 0.32, 0.26, 0.21, 0.16, 0.105])
    torch.testing.assert_close(std_dev, expected, atol=0.7 * 0.011, rtol=0)


def test_zero_noise_sde_is_the_euler_ode():
    policy, feats = _policy(noise_level=0.0)
    gen = torch.Generator().manual_seed(3)
    traj, chain, lp = policy.sample(feats, group=1, generator=gen)
    noise = chain[:, 0, 0]
    ode, ode_chain = policy.actor.sample_from_condition(
        policy.actor.encode_condition(feats), noise, steps=5, return_chain=True
    )
    torch.testing.assert_close(traj[:, 0], ode, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(chain[:, 0], ode_chain, atol=1e-5, rtol=1e-5)
    assert torch.all(lp == 0)


def test_log_prob_recomputes_sampled_values_exactly():
    policy, feats = _policy()
    traj, chain, lp = policy.sample(feats, group=4, generator=torch.Generator().manual_seed(0))
    assert traj.shape == (3, 4, 8, 3) and chain.shape == (3, 4, 6, 8, 3) and lp.shape == (3, 4, 5)
    again = policy.log_prob(feats, chain)
    torch.testing.assert_close(again, lp, atol=1e-4, rtol=1e-5)
    # the chain's samples differ across the group, and the final state denormalises to the plan
    assert (chain[:, 0, -1] - chain[:, 1, -1]).abs().max() > 1e-3
    torch.testing.assert_close(policy.actor.normalizer.denormalize(chain[:, :, -1]), traj)


def test_gaussian_log_prob_and_mean_by_hand():
    x, mu = torch.zeros(1, 8, 3), torch.ones(1, 8, 3)
    lp = gaussian_log_prob(x, mu, 2.0)
    assert float(lp) == pytest.approx(24 * (-1 / 8 - math.log(2.0) - 0.5 * math.log(2 * math.pi)))
    # with s = 0 the mean is an Euler step along v = (x - x0)/σ
    x, x0 = torch.tensor([2.0]), torch.tensor([1.0])
    assert float(sde_mean(x, x0, 0.5, 0.25, 0.0)) == pytest.approx(2.0 + (2.0 - 1.0) / 0.5 * -0.25)


def test_group_advantages():
    r = torch.tensor([[1.0, 0.0, 0.5, 0.5], [0.7, 0.7, 0.7, 0.7]])
    adv, keep = group_advantages(r, std_floor=0.05)
    std = r[0].std(unbiased=False)
    torch.testing.assert_close(adv[0], (r[0] - 0.5) / std)
    assert keep.tolist() == [True, False] and torch.all(adv[1] == 0)
    assert step_discount(3, 0.5).tolist() == [0.25, 0.5, 1.0]


def _rollout(policy, feats, g=4):
    traj, chain, lp = policy.sample(feats, group=g, generator=torch.Generator().manual_seed(1))
    adv = torch.randn(chain.shape[0], g, generator=torch.Generator().manual_seed(2))
    return TensorDict(
        {
            "chain": chain,
            "sample_log_prob": lp,
            "advantage": adv,
            "future": traj[:, 0],
            "features": TensorDict(feats.tensors(), batch_size=[chain.shape[0]]),
        },
        batch_size=[chain.shape[0]],
    )


def test_first_update_ratio_is_one_and_only_the_actor_learns():
    policy, feats = _policy()
    loss = ChainGRPOLoss(policy, clip_epsilon=0.2, kl_coef=0.1, bc_coef=0.0, gamma_denoise=0.8)
    td = _rollout(policy, feats)
    out = loss(td)
    assert float(out["clip_fraction"]) == 0 and float(out["ratio_mean"]) == pytest.approx(1.0, abs=1e-4)
    expected = -(td["advantage"][..., None] * step_discount(5, 0.8)).mean()
    assert float(out["loss_policy"].detach()) == pytest.approx(float(expected), abs=1e-4)
    assert float(out["loss_kl"]) == pytest.approx(0.0, abs=1e-8)  # actor == base before any update
    (out["loss_policy"] + out["loss_kl"]).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.actor.parameters())
    assert all(p.grad is None for p in policy.base.parameters())


def test_kl_grows_after_the_actor_moves():
    policy, feats = _policy()
    loss = ChainGRPOLoss(policy, kl_coef=1.0, bc_coef=0.1)
    td = _rollout(policy, feats)
    with torch.no_grad():
        for p in policy.actor.parameters():
            p.add_(0.01 * torch.randn_like(p))
    out = loss(td)
    assert float(out["loss_kl"]) > 0 and float(out["loss_bc"]) > 0 and float(out["approx_kl"]) >= 0


def test_shaped_reward_with_navsim_weights_is_pdms():
    from coworld_rl.rewards import metric_cache, score
    from coworld_rl.rewards.shaping import RewardConfig, reward_parts
    from coworld_rl.testing import synthetic_scenes

    scenes = metric_cache(synthetic_scenes(4))
    traj = torch.stack([torch.from_numpy(s.future) for s in scenes])[:, None].repeat(1, 3, 1, 1).double()
    traj[:, 1, :, 0] *= 0.5  # slower
    traj[:, 2, :, 1] += 6.0  # off to the right
    res = score(scenes, traj)
    shaped = reward_parts(res, RewardConfig(metric="shaped"))["reward"]
    torch.testing.assert_close(shaped, res["pdms"].float(), atol=1e-5, rtol=0)
    no_comfort = reward_parts(res, RewardConfig(metric="shaped", w_comfort=0.0, use_dac=False))["reward"]
    assert no_comfort.shape == (4, 3) and torch.isfinite(no_comfort).all()
    with pytest.raises(ValueError, match="metric"):
        RewardConfig(metric="speed")


def test_rl_loop_end_to_end_exact_resume_and_loads(tmp_path, monkeypatch):
    """Stage 3 on fake frozen models -> TorchRL loop; 3 iterations straight == 1 + resume 2 (bit for
    bit); a resume with another config is refused naming the field; the rl planner loads."""
    from safetensors.torch import load_file
    from test_stage3 import train_fake_stage3

    from coworld_rl.data import collate
    from coworld_rl.rewards import metric_cache
    from coworld_rl.rl.train import GRPOConfig, RLConfig, run
    from coworld_rl.testing import synthetic_scenes

    train = metric_cache(synthetic_scenes(24, seed=1))
    test = metric_cache([s.replace(split="test") for s in synthetic_scenes(6, seed=2)])
    data = train_fake_stage3(tmp_path, monkeypatch, train, test, steps=4)

    def cfg(iters, out, **kw):
        return RLConfig(
            stage3=tmp_path / "runs" / "stage3",
            data=data,
            out=tmp_path / out,
            subset="all",
            iterations=iters,
            scenes_per_iter=6,
            group_size=4,
            minibatch_scenes=3,
            ckpt_every=1,
            sde=SDEConfig(steps=4),
            grpo=GRPOConfig(bc_coef=0.1),
            threads=1,
            feature_batch=8,
            **kw,
        )

    import coworld_rl.models.hmef as H_mod

    descs, compute = [], H_mod.compute_features_for
    monkeypatch.setattr(H_mod, "compute_features_for", lambda *a, **k: descs.append(a[-1]) or compute(*a, **k))
    straight = run(cfg(3, "a"))
    assert set(straight) >= {"before", "after"} and straight["count"] == 6
    assert "rl features" not in descs  # the train features are Stage 3's cache, not computed again
    assert (tmp_path / "runs" / "stage3" / "features" / "train.safetensors").is_file()
    rows = [json.loads(l) for l in (tmp_path / "a" / "rl" / "metrics.jsonl").read_text().splitlines()]
    it_rows = [r for r in rows if "rollout/reward" in r]
    assert [r["step"] for r in it_rows] == [1, 2, 3]
    assert 0 <= it_rows[0]["rollout/pdms"] <= 1 and it_rows[0]["rollout/endpoint_spread_m"] > 0
    kept = [r for r in it_rows if "first/ratio_dev_max" in r]
    assert kept and all(r["first/ratio_dev_max"] < 1e-5 for r in kept)  # exact first-minibatch ratios
    assert any(r["train/grad_norm"] > 0 for r in kept)  # the actor was updated (so the resume check means something)
    assert all(r["time/score_s"] > 0 and r["time/sample_s"] > 0 for r in it_rows)
    run(cfg(1, "b"))
    with pytest.raises(SystemExit, match=r"different config \(lr .* -> 0\.0003, seed 0 -> 1\)"):
        run(cfg(3, "b", lr=3e-4, seed=1))
    run(cfg(3, "b"))  # resumes at iteration 1
    wa = load_file(tmp_path / "a" / "rl" / "checkpoint" / "model.safetensors")
    wb = load_file(tmp_path / "b" / "rl" / "checkpoint" / "model.safetensors")
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    rows_b = [json.loads(l) for l in (tmp_path / "b" / "rl" / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows_b if "rollout/reward" in r] == [1, 2, 3]
    assert "HMEF w/ RL" in (tmp_path / "b" / "rl" / "tables.md").read_text()
    per_scene = json.loads((tmp_path / "b" / "rl" / "per_scene.json").read_text())
    assert len(per_scene["before"]) == len(per_scene["after"]) == 6

    from coworld_rl.models.registry import planner_from_checkpoint

    planner = planner_from_checkpoint(tmp_path / "b" / "rl")
    plan = planner.plan(collate(test))
    assert plan.shape == (6, 8, 3) and torch.isfinite(plan).all()


# ------------------------------------------------------------------ exact ratios (issue 10, item 1)
def _trained_style_policy(dtype=torch.float32, steps=6, b=4):
    """HMEF with dropout 0.1, left in train mode (as a trainer leaves it), a few real Adam steps."""
    feats = fake_features(b, seed=5)
    model = make_model(feats, dropout=0.1).train()
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    future = torch.randn(b, 8, 3, generator=torch.Generator().manual_seed(6)) * 3
    for _ in range(3):
        out = model.loss(feats, future)
        opt.zero_grad()
        (out["loss_diff"] + out["loss_fusion"]).backward()
        opt.step()
    policy = FlowSDEPolicy(H.HMEFPlanner(model, steps=steps), SDEConfig(steps=steps, noise_level=0.4)).to(dtype)
    policy.actor.train()  # exact_mode must switch dropout off by itself
    return policy, feats, future


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_log_prob_of_stored_chain_equals_sampling_value(dtype):
    policy, feats, _ = _trained_style_policy(dtype)
    traj, chain, lp = policy.sample(feats, group=5, generator=torch.Generator().manual_seed(0))
    assert lp.dtype == dtype and chain.dtype == dtype
    again = policy.log_prob(feats, chain)
    assert float((again.detach() - lp).abs().max()) == 0.0  # bit for bit: the same function, row-independent
    # a minibatch of other rows: float32 GEMM kernels depend on the row count (~1 ulp of μ), so
    # equal to 1e-5 in log p there (exact in float64 to 1e-12)
    sub = policy.log_prob(feats.index(torch.tensor([2, 0])), chain[[2, 0]])
    torch.testing.assert_close(sub.detach(), lp[[2, 0]], atol=1e-5 if dtype == torch.float32 else 1e-12, rtol=0)
    assert policy.actor.training  # the caller's mode is restored


def test_first_minibatch_ratio_is_one_with_dropout_flat_rows():
    from coworld_rl.rl.policy import ChainActor, encode_rows

    policy, feats, future = _trained_style_policy()
    g = 4
    idx = torch.arange(feats.batch_size).repeat_interleave(g)
    rows = TensorDict(
        {"features": TensorDict(feats.index(idx).tensors(), batch_size=[len(idx)]), "scene_index": idx},
        batch_size=[len(idx)],
    )
    ChainActor(policy, torch.Generator().manual_seed(3))(rows)
    assert (
        rows["action"].shape == (16, 8, 3)
        and rows["action_log_prob"].shape == (16, 6)
        and rows["chain"].shape == (16, 7, 8, 3)
    )
    rows["advantage"] = torch.randn(16)
    rows["future"] = future[idx]
    loss = ChainGRPOLoss(policy, kl_coef=0.1, bc_coef=0.1)
    perm = torch.randperm(16, generator=torch.Generator().manual_seed(4))[:7]
    out = loss(rows[perm])
    assert float(out["ratio_dev_max"]) < 1e-5 and float(out["clip_fraction"]) == 0
    lp = policy.log_prob_rows(encode_rows(policy.actor, feats.index(idx), idx), rows["chain"])
    assert (lp.detach() - rows["action_log_prob"]).abs().max() < 1e-5
    # the old bug, for contrast: recomputing with dropout on moves log p far from the sampled value
    with torch.no_grad():
        cond = policy.actor.train().encode_condition(feats).repeat_interleave(g)
        x0 = policy.actor.denoise_step(rows["chain"][:, 0], 0.0, cond).x0_fused
        mu = sde_mean(rows["chain"][:, 0], x0, 1.0, policy.sigmas[1], policy.stds[0])
        noisy_lp = gaussian_log_prob(rows["chain"][:, 1], mu, policy.step_std_dev()[0])
    assert (noisy_lp - rows["action_log_prob"][:, 0]).abs().max() > 1e-2
    # only the last K' steps are recomputed when train_steps is set
    out2 = ChainGRPOLoss(policy, kl_coef=0.0, bc_coef=0.0, train_steps=2)(rows[perm])
    assert float(out2["ratio_dev_max"]) < 1e-5


def test_config_changes_name_nested_fields():
    from coworld_rl.checkpoint import to_jsonable
    from coworld_rl.rl.train import GRPOConfig, RLConfig
    from coworld_rl.trainer import config_changes

    a = to_jsonable(RLConfig())
    changes = config_changes(a, RLConfig(lr=3e-4, iterations=7, grpo=GRPOConfig(clip_epsilon=0.1)))
    assert list(changes) == ["grpo.clip_epsilon", "iterations", "lr"] and changes["lr"][1] == 3e-4
    with pytest.raises(ValueError, match="eval_split"):
        RLConfig(eval_split="train")
    with pytest.raises(ValueError, match="gamma_denoise"):
        GRPOConfig(gamma_denoise=0.0)
