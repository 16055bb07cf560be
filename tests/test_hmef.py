"""HMEF (Stage 3) unit tests on synthetic expert tokens."""

from __future__ import annotations

import pytest
import torch

from coworld_rl.models import hmef as H

D_VLM, D_J, D_G = 24, 16, 12
SIZES = {"sem": 8, "geo": 8, "dyn": 4, "traj": 16}


def fake_features(b: int, sizes=SIZES, seed: int = 0, l_ctx: int = 10) -> H.HMEFFeatures:
    g = torch.Generator().manual_seed(seed)
    return H.HMEFFeatures(
        **{e: torch.randn(b, sizes.get(e, 0), D_VLM, generator=g) for e in H.EXPERTS},
        ctx=torch.randn(b, l_ctx, D_VLM, generator=g),
        ctx_mask=torch.rand(b, l_ctx, generator=g) > 0.3,
        jepa=torch.randn(b, 6, D_J, generator=g),
        geo_scene=torch.randn(b, 6, D_G, generator=g),
        history=torch.randn(b, 4, 3, generator=g),
        velocity=torch.randn(b, 2, generator=g) * 10,
        acceleration=torch.randn(b, 2, generator=g),
        command=torch.randint(0, 4, (b,), generator=g),
    )


def small_cfg(**kw) -> H.HMEFConfig:
    base = dict(d_model=32, n_heads=4, n_layers=2, expert_layers=1, n_latents=3, mlp_ratio=2.0)
    return H.HMEFConfig(**{**base, **kw})


def make_model(feats=None, **kw) -> H.HMEF:
    feats = feats if feats is not None else fake_features(4)
    m = H.HMEF(small_cfg(**kw), H.input_dims(feats))
    m.normalizer.fit(torch.randn(64, 8, 3) * torch.tensor([20.0, 2.0, 0.1]) + torch.tensor([30.0, 0.0, 0.0]))
    # adaLN-Zero makes every block an identity at init; perturb so tests see a real network
    with torch.no_grad():
        for p in m.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    return m


def test_shapes_and_condition_reuse():
    f = fake_features(5)
    m = make_model(f).eval()
    cond = m.encode_condition(f)
    assert cond.scene.shape == (5, 3 * 3, 32) and cond.expert.shape == (5, 4, 8, 32) and cond.ego.shape == (5, 32)
    x = torch.randn(5, 8, 3)
    out = m.denoise_step(x, 0.3, cond)
    assert out.x0_fused.shape == (5, 8, 3) and out.velocity.shape == (5, 8, 3)
    assert out.x0_per_expert.shape == (5, 4, 8, 3) and out.tau.shape == (5,)
    # G samples per scene: the repeated condition gives the same numbers as the original rows
    g = 3
    rep = m.denoise_step(x.repeat_interleave(g, 0), 0.3, cond.repeat_interleave(g))
    torch.testing.assert_close(rep.x0_fused[::g], out.x0_fused, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(rep.x0_fused[1::g], out.x0_fused, rtol=1e-5, atol=1e-5)
    traj, chain = m.sample_from_condition(cond, torch.randn(5, 8, 3), steps=5, return_chain=True)
    assert traj.shape == (5, 8, 3) and chain.shape == (5, 6, 8, 3)
    assert torch.isfinite(traj).all()


def test_step_exposes_rl_quantities_and_euler_chain():
    f = fake_features(3)
    m = make_model(f).eval()
    cond = m.encode_condition(f)
    noise = torch.randn(3, 8, 3)
    traj, chain = m.sample_from_condition(cond, noise, steps=10, return_chain=True)
    grid = H.time_grid(10)
    torch.testing.assert_close(chain[:, 0], noise)
    for k in range(10):
        out = m.denoise_step(chain[:, k], grid[k], cond)
        # velocity is (x0_fused - x)/(1 - tau) and the fused x0 is the α-mix of the experts
        torch.testing.assert_close(out.velocity, (out.x0_fused - chain[:, k]) / (1 - grid[k]))
        torch.testing.assert_close(out.x0_fused, (m.alpha[None, :, None, None] * out.x0_per_expert).sum(1))
        torch.testing.assert_close(
            chain[:, k + 1], chain[:, k] + (grid[k + 1] - grid[k]) * out.velocity, rtol=1e-5, atol=1e-5
        )
    # last Euler step lands on the fused clean prediction; the plan is its denormalisation
    torch.testing.assert_close(traj, m.normalizer.denormalize(chain[:, -1]))
    with pytest.raises(ValueError):
        m.denoise_step(chain[:, 0], 1.0, cond)


def test_seeded_sampling_is_deterministic_and_scene_noise_is_batch_independent():
    f = fake_features(4)
    m = make_model(f).eval()
    planner = H.HMEFPlanner(m)
    a, ca = planner.sample(f, generator=torch.Generator().manual_seed(7))
    b, cb = planner.sample(f, generator=torch.Generator().manual_seed(7))
    c, _ = planner.sample(f, generator=torch.Generator().manual_seed(8))
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(ca, cb)
    assert not torch.allclose(a, c)
    n1 = H.scene_noise(["x", "y", "z"], 0, (8, 3))
    n2 = H.scene_noise(["z"], 0, (8, 3))
    torch.testing.assert_close(n1[2], n2[0])
    assert not torch.allclose(H.scene_noise(["x"], 1, (8, 3)), n1[:1])


def test_fusion_loss_only_updates_fusion_logits():
    f = fake_features(6)
    m = make_model(f).train()
    fut = torch.randn(6, 8, 3) * 5
    out = m.loss(f, fut, generator=torch.Generator().manual_seed(0))
    out["loss_fusion"].backward(retain_graph=True)
    assert m.fusion_logits.grad is not None and m.fusion_logits.grad.abs().sum() > 0
    touched = [
        n for n, p in m.named_parameters() if n != "fusion_logits" and p.grad is not None and p.grad.abs().sum() > 0
    ]
    assert touched == []
    m.zero_grad()
    out["loss_diff"].backward()
    assert m.fusion_logits.grad is None or m.fusion_logits.grad.abs().sum() == 0
    assert m.heads["sem"].weight.grad.abs().sum() > 0 and m.expert_enc["dyn"].proj.weight.grad.abs().sum() > 0
    assert set(out) >= {"loss_diff", "loss_fusion", "alpha_sem", "mse_traj", "fused_mse"}


def test_alpha_uniform_at_init_and_disabled_group_dropped():
    f = fake_features(3, sizes={"sem": 8, "geo": 0, "dyn": 4, "traj": 16})
    dims = H.input_dims(f)
    assert dims.experts == ("sem", "dyn", "traj")
    m = H.HMEF(small_cfg(), dims)
    torch.testing.assert_close(m.alpha, torch.full((3,), 1 / 3))
    m.normalizer.fit(torch.randn(10, 8, 3))
    out = m.denoise_step(torch.randn(3, 8, 3), 0.5, m.encode_condition(f))
    assert out.x0_per_expert.shape == (3, 3, 8, 3)
    # a missing group the model was built with is an error, not a silent zero
    with pytest.raises(ValueError, match="dyn"):
        m.encode_condition(fake_features(3, sizes={"sem": 8, "dyn": 0, "traj": 16}))


def test_normalizer_round_trip_and_range():
    n = H.ActionNormalizer()
    fut = torch.randn(100, 8, 3) * torch.tensor([20.0, 3.0, 0.2]) + torch.tensor([40.0, 0.0, 0.0])
    n.fit(fut, margin=0.0)
    z = n.normalize(fut)
    assert z.min() >= -1 - 1e-5 and z.max() <= 1 + 1e-5
    torch.testing.assert_close(z.amin((0, 1)), -torch.ones(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(n.denormalize(z), fut, atol=1e-4, rtol=1e-5)
    n.fit(fut, per_step=True, margin=0.1)
    torch.testing.assert_close(n.denormalize(n.normalize(fut)), fut, atol=1e-4, rtol=1e-5)
    assert n.normalize(fut).abs().max() < 1
    # saved with the weights (buffers), so the checkpoint carries the ranges
    assert {"lo", "hi", "fitted"} <= set(n.state_dict())
    # degenerate coordinate (ψ always 0) does not divide by zero
    flat = fut.clone()
    flat[..., 2] = 0
    n.fit(flat)
    assert torch.isfinite(n.normalize(flat)).all()


def test_step_assignment():
    m = H.step_assignment(16, 8)
    assert m.shape == (8, 16)
    torch.testing.assert_close(m.sum(1), torch.ones(8))
    assert m[0, 0] == 0.5 and m[0, 1] == 0.5 and m[1, 2] == 0.5
    m = H.step_assignment(4, 8)
    assert (m.argmax(1) == torch.tensor([0, 0, 1, 1, 2, 2, 3, 3])).all()
    torch.testing.assert_close(H.step_assignment(8, 8), torch.eye(8))


def test_fully_masked_context_is_finite():
    f = fake_features(2)
    f.ctx_mask[:] = False
    m = make_model(f)
    out = m.denoise_step(torch.randn(2, 8, 3), 0.2, m.encode_condition(f))
    assert torch.isfinite(out.x0_fused).all()


def test_per_expert_chain_option():
    f = fake_features(2)
    m = make_model(f, chain="per_expert").eval()
    cond = m.encode_condition(f)
    noise = torch.randn(2, *m.noise_shape())
    assert noise.shape == (2, 4, 8, 3)
    traj, chain = m.sample_from_condition(cond, noise, steps=5, return_chain=True)
    assert traj.shape == (2, 8, 3) and chain.shape == (2, 6, 4, 8, 3)
    torch.testing.assert_close(traj, m.normalizer.denormalize(m.fuse(chain[:, -1])))


@pytest.mark.parametrize("planner", ["hmef", "ae", "ae-seq"])
def test_training_reduces_loss(planner):
    """Tokens that encode the target: a few dozen steps must cut the denoising loss (HMEF, and the
    action expert, which reads the same tokens as plain context)."""
    torch.manual_seed(0)
    f = fake_features(32)
    fut = torch.randn(32, 8, 3) * torch.tensor([10.0, 2.0, 0.1])
    f.traj[:, :8, :3] = fut / torch.tensor([10.0, 2.0, 0.1])  # token t carries step t's pose
    m = H.HMEF(small_cfg(planner=planner), H.input_dims(f))
    m.normalizer.fit(fut)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(0)

    def eval_loss():
        with torch.no_grad():
            return float(m.loss(f, fut, generator=torch.Generator().manual_seed(1))["loss_diff"])

    before = eval_loss()
    for _ in range(60):
        out = m.loss(f, fut, generator=g)
        opt.zero_grad()
        (out["loss_diff"] + out["loss_fusion"]).backward()
        opt.step()
    assert eval_loss() < 0.6 * before


def test_uncompressed_action_expert_reads_every_real_token_and_no_padding():
    """``ae-seq``: C is the VLM sequence itself (ctx then every expert group), one token each; the
    joint attention hides the ctx padding, so a padded token's value moves nothing, a real one does."""
    f = fake_features(4)
    m = make_model(f, planner="ae-seq").eval()
    assert m.experts == ("ae",) and len(m.perceivers) == 0 and m.seq_in is not None
    cond = m.encode_condition(f)
    n_tok = f.ctx.shape[1] + sum(getattr(f, e).shape[1] for e in H.EXPERTS)
    assert cond.scene.shape == (4, n_tok, 32) and cond.scene_mask.shape == (4, n_tok)
    assert torch.equal(cond.scene_mask[:, : f.ctx.shape[1]], f.ctx_mask) and cond.scene_mask[:, f.ctx.shape[1] :].all()
    x = torch.randn(4, 8, 3)
    base = m.denoise_step(x, 0.4, cond).x0_fused

    def moved(**change):
        g = H.HMEFFeatures(**{**f.tensors(), **change})
        return (m.denoise_step(x, 0.4, m.encode_condition(g)).x0_fused - base).abs().max()

    pad = ~f.ctx_mask
    assert pad.any() and f.ctx_mask.any()
    noise = lambda t: t + torch.randn(t.shape, generator=torch.Generator().manual_seed(3))  # noqa: E731  (a constant shift would vanish in the LayerNorm)
    assert moved(ctx=torch.where(pad[..., None], noise(f.ctx), f.ctx)) == 0  # padding: hidden
    assert moved(ctx=torch.where(f.ctx_mask[..., None], noise(f.ctx), f.ctx)) > 1e-3  # real context tokens are read
    assert moved(sem=noise(f.sem)) > 1e-3 and moved(jepa=noise(f.jepa)) == 0
    # a shared condition expanded over G samples keeps its mask
    rep = cond.repeat_interleave(3)
    assert torch.equal(rep.scene_mask, cond.scene_mask.repeat_interleave(3, 0))
    traj, _ = m.sample_from_condition(rep, torch.randn(12, 8, 3), steps=3)
    assert traj.shape == (12, 8, 3) and torch.isfinite(traj).all()


def test_config_validation():
    with pytest.raises(ValueError):
        H.HMEFConfig(d_model=30, n_heads=4)
    with pytest.raises(ValueError):
        H.HMEFConfig(experts=("sem", "bogus"))
    with pytest.raises(ValueError):
        H.HMEFConfig(chain="both")
    with pytest.raises(ValueError, match="planner"):
        H.HMEFConfig(planner="dit")


def test_action_expert_reads_the_vlm_sequence_only():
    """Table 5's VLM+AE: one branch, no expert features, every VLM token in one Perceiver, no teachers."""
    f = fake_features(4)
    m = make_model(f, planner="ae").eval()
    assert m.experts == ("ae",) and m.sources == ("vlm",) and len(m.expert_enc) == 0 and set(m.perceivers) == {"vlm"}
    cond = m.encode_condition(f)
    hmef = make_model(f).encode_condition(f)
    assert cond.scene.shape == hmef.scene.shape == (4, 3 * 3, 32)  # the width of HMEF's C
    assert cond.expert.shape == (4, 1, 8, 32) and not cond.expert.any()
    x = torch.randn(4, 8, 3)
    base = m.denoise_step(x, 0.4, cond)
    assert base.x0_per_expert.shape == (4, 1, 8, 3) and m.alpha_dict() == {"ae": 1.0}
    torch.testing.assert_close(base.x0_fused, base.x0_per_expert[:, 0])

    def moved(**change):
        g = H.HMEFFeatures(**{**f.tensors(), **change})
        return (m.denoise_step(x, 0.4, m.encode_condition(g)).x0_fused - base.x0_fused).abs().max()

    assert moved(sem=f.sem + 1.0) > 1e-4 and moved(traj=f.traj + 1.0) > 1e-4  # expert tokens are plain context
    assert moved(jepa=f.jepa + 1.0) == 0 and moved(geo_scene=f.geo_scene + 1.0) == 0  # teachers are not read
    # an EgoT-only Stage 2 (empty expert groups) still conditions the action expert
    egot = fake_features(4, sizes={"traj": 16})
    assert torch.isfinite(make_model(egot, planner="ae").encode_condition(egot).scene).all()
    traj, _ = m.sample_from_condition(cond, torch.randn(4, 8, 3), steps=4)
    assert traj.shape == (4, 8, 3) and torch.isfinite(traj).all()
