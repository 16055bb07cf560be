"""Stage-1 world model: loss masking, per-token timesteps, cond gradients / mask, sampling,
checkpoint errors, and the three commands end to end on a tiny synthetic data dir."""

import json

import numpy as np
import pytest
import torch

from coworld_rl.checkpoint import CheckpointError, save_checkpoint, to_jsonable
from coworld_rl.models.wm import (
    DiTConfig,
    VAEConfig,
    WorldModel,
    WorldModelConfig,
    clip_frames,
    frechet_distance,
    future_flow_loss,
    psnr,
    ssim,
    swap_partners,
    write_synthetic_data,
)
from coworld_rl.testing import synthetic_scenes


def tiny_cfg(**kw):
    return WorldModelConfig(
        vae=VAEConfig(base_dim=4, z_dim=4, dim_mult=(1, 2, 2, 2), image_size=32),
        dit=DiTConfig(num_heads=2, head_dim=16, ffn_dim=32, num_layers=1, freq_dim=16),
        cond_dim=24,
        **{"cond_drop": 0.0, **kw},
    )


@pytest.fixture(scope="module")
def wm():
    torch.manual_seed(0)
    return WorldModel(tiny_cfg())


@pytest.fixture(scope="module")
def clip(wm):
    frames = torch.from_numpy(clip_frames(synthetic_scenes(2, image_size=32)))
    z = wm.encode_frames(frames)
    return z[:, :, :4], z[:, :, 4:]


def test_encode_frames_one_latent_frame_per_frame(wm, clip):
    zh, zf = clip
    assert zh.shape == (2, 4, 4, 4, 4) and zf.shape == (2, 4, 8, 4, 4)
    assert not zh.requires_grad
    assert wm.decode_latents(zf).shape == (2, 8, 3, 32, 32)
    # frames are encoded independently: history alone gives the same latents
    frames = torch.from_numpy(clip_frames(synthetic_scenes(2, image_size=32)))
    assert torch.allclose(wm.encode_frames(frames[:, :4]), zh, atol=1e-5)


def test_encode_frames_channels_last_gives_the_default_layouts_latents(wm):
    """encode_frames runs the VAE channels-last for speed; the latents are the plain call's to float32
    rounding. On the Intel AVX-512 machine they were equal bit for bit; on an AMD EPYC 84 % of them
    differ, by at most 1.8e-7 (oneDNN picks other kernels per layout and CPU)."""
    frames = torch.from_numpy(clip_frames(synthetic_scenes(3, image_size=32)))
    x = frames.reshape(-1, 3, 1, 32, 32).float() / 127.5 - 1.0
    with torch.no_grad():
        plain = wm.vae.encode(x).latent_dist.mode()  # (B*F, C, 1, h', w')
    plain = wm.normalise(plain.reshape(3, 12, *plain.shape[1:2], *plain.shape[-2:]).transpose(1, 2))
    got = wm.encode_frames(frames)
    torch.testing.assert_close(got, plain, rtol=1e-5, atol=1e-6)


def test_per_token_timesteps_zero_on_history(wm, clip):
    zh, zf = clip
    t = wm.timesteps(zh, zf, torch.tensor([0.25, 0.5]))
    tpf = wm.tokens_per_frame(zh)
    assert t.shape == (2, 12 * tpf)
    assert (t[:, : 4 * tpf] == 0).all() and (t[0, 4 * tpf :] == 250).all() and (t[1, 4 * tpf :] == 500).all()


def test_history_tokens_carry_no_loss(wm, clip, monkeypatch):
    zh, zf = clip
    cond = torch.randn(2, 5, 24)
    sigma, noise = torch.tensor([0.3, 0.8]), torch.randn_like(zf)
    base = wm.flow_loss(zh, zf, cond, sigma=sigma, noise=noise)["loss_flow"]
    real = wm.velocity

    def perturbed(frames):
        def velocity(*a, **k):
            out = real(*a, **k).clone()
            out[:, :, frames] += 100.0 * torch.randn_like(out[:, :, frames])
            return out

        return velocity

    monkeypatch.setattr(wm, "velocity", perturbed(slice(0, 4)))  # junk on history-token outputs
    assert torch.allclose(wm.flow_loss(zh, zf, cond, sigma=sigma, noise=noise)["loss_flow"], base)
    monkeypatch.setattr(wm, "velocity", perturbed(slice(4, 12)))  # junk on future-token outputs
    assert wm.flow_loss(zh, zf, cond, sigma=sigma, noise=noise)["loss_flow"] > base + 1.0
    # and the gradient w.r.t. the history outputs is exactly zero
    pred = torch.randn(2, 4, 12, 4, 4, requires_grad=True)
    future_flow_loss(pred, zf, 4, sigma)["loss_flow"].backward()
    assert (pred.grad[:, :, :4] == 0).all() and (pred.grad[:, :, 4:] != 0).any()


def test_target_is_noise_minus_future(wm, clip, monkeypatch):
    zh, zf = clip
    sigma, noise = torch.tensor([0.3, 0.8]), torch.randn_like(zf)
    seen = {}

    def velocity(z_hist, z_noisy, s, cond, mask=None):
        seen["z_noisy"] = z_noisy
        return torch.cat([z_hist, noise - zf], 2)  # the exact target on future tokens

    monkeypatch.setattr(wm, "velocity", velocity)
    assert wm.flow_loss(zh, zf, torch.zeros(2, 1, 24), sigma=sigma, noise=noise)["loss_flow"] == 0
    s = sigma.view(2, 1, 1, 1, 1)
    assert torch.allclose(seen["z_noisy"], (1 - s) * zf + s * noise)


def test_gradients_reach_cond_and_mask_is_exact(wm, clip):
    zh, zf = clip
    cond = torch.randn(2, 6, 24, requires_grad=True)
    mask = torch.ones(2, 6, dtype=torch.bool)
    mask[1, 3:] = False
    wm.flow_loss(zh, zf, cond, mask)["loss_flow"].backward()
    g = cond.grad.abs().sum(-1)
    assert (g[0] > 0).all() and (g[1, :3] > 0).all() and (g[1, 3:] == 0).all()
    with torch.no_grad():
        sig = torch.tensor([0.5])
        padded = wm.velocity(zh[1:], zf[1:], sig, cond[1:], mask[1:])
        short = wm.velocity(zh[1:], zf[1:], sig, cond[1:, :3])
        unmasked = wm.velocity(zh[1:], zf[1:], sig, cond[1:])
    assert torch.allclose(padded, short, atol=1e-5) and not torch.allclose(padded, unmasked, atol=1e-4)
    with pytest.raises(ValueError, match="cond_dim=24"):
        wm.flow_loss(zh, zf, torch.randn(2, 3, 7))


def test_sample_shape_determinism_and_condition_dependence(wm, clip):
    zh, _ = clip
    cond = torch.randn(2, 4, 24)
    a = wm.sample(zh, cond, steps=3, generator=torch.Generator().manual_seed(1))
    b = wm.sample(zh, cond, steps=3, generator=torch.Generator().manual_seed(1))
    c = wm.sample(zh, cond + 1.0, steps=3, generator=torch.Generator().manual_seed(1))
    assert a.shape == (2, 4, 8, 4, 4) and torch.equal(a, b) and not torch.allclose(a, c)
    s = wm.sigmas(20)
    assert s.shape == (21,) and s[0] == 1 and s[-1] == 0 and (s[1:] < s[:-1]).all()


def test_cond_dropout_and_classifier_free_guidance(clip):
    torch.manual_seed(0)
    model = WorldModel(tiny_cfg(cond_drop=0.5))
    zh, zf = clip
    cond = torch.randn(2, 5, 24, requires_grad=True)
    null, mask = model.drop_cond(cond, None, torch.tensor([False, True]))
    assert torch.equal(null[0], cond[0]) and (null[1] == 0).all()
    assert mask[0].all() and mask[1].tolist() == [True, False, False, False, False]
    null.sum().backward()
    assert (cond.grad[0] == 1).all() and (cond.grad[1] == 0).all()
    model.eval()  # no dropout at eval: the loss is deterministic given sigma and noise
    kw = dict(sigma=torch.tensor([0.4, 0.6]), noise=torch.randn_like(zf))
    assert torch.equal(
        model.flow_loss(zh, zf, cond, **kw)["loss_flow"], model.flow_loss(zh, zf, cond, **kw)["loss_flow"]
    )
    g = lambda: torch.Generator().manual_seed(3)  # noqa: E731
    c = cond.detach()
    plain = model.sample(zh, c, steps=2, generator=g(), guidance=1.0)
    assert not torch.equal(plain, model.sample(zh, c, steps=2, generator=g(), guidance=3.0))
    # guidance 0 is the unconditional model: the condition no longer matters
    assert torch.allclose(
        model.sample(zh, c, steps=2, generator=g(), guidance=0.0),
        model.sample(zh, c + 5.0, steps=2, generator=g(), guidance=0.0),
        atol=1e-5,
    )


def test_flow_loss_falls_when_overfitting_one_batch(clip):
    torch.manual_seed(0)
    model = WorldModel(tiny_cfg())
    zh, zf = clip
    cond = torch.randn(2, 4, 24)
    sigma, noise = torch.tensor([0.3, 0.7]), torch.randn_like(zf)
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    losses = []
    for _ in range(40):
        loss = model.flow_loss(zh, zf, cond, sigma=sigma, noise=noise)["loss_flow"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert losses[-1] < 0.5 * losses[0]
    assert all(not p.requires_grad for p in model.vae.parameters())


def _save(wm, path, stage="stage1", files=None, state=None):
    cfg = {"model": to_jsonable(wm.cfg)}
    save_checkpoint(
        path,
        state_dict=state if state is not None else wm.state_dict(),
        config=cfg,
        stage=stage,
        step=1,
        extra_files=wm.extra_files() if files is None else files,
    )
    return path


def test_checkpoint_round_trip_and_clear_errors(wm, clip, tmp_path):
    zh, _ = clip
    path = _save(wm, tmp_path / "ok")
    back = WorldModel.from_checkpoint(path)
    cond = torch.randn(2, 3, 24)
    g = lambda: torch.Generator().manual_seed(0)  # noqa: E731
    assert torch.equal(back.sample(zh, cond, steps=2, generator=g()), wm.sample(zh, cond, steps=2, generator=g()))
    with pytest.raises(CheckpointError, match="does not exist"):
        WorldModel.from_checkpoint(tmp_path / "nowhere")
    with pytest.raises(CheckpointError, match="stage 'vae'"):
        WorldModel.from_checkpoint(_save(wm, tmp_path / "wrong_stage", stage="vae"))
    with pytest.raises(CheckpointError, match="dit_config.json is missing"):
        files = {k: v for k, v in wm.extra_files().items() if k != "dit_config.json"}
        WorldModel.from_checkpoint(_save(wm, tmp_path / "no_cfg", files=files))
    with pytest.raises(CheckpointError, match="does not fit the model"):
        state = {k: v for k, v in wm.state_dict().items() if not k.startswith("dit.blocks.0.ffn")}
        WorldModel.from_checkpoint(_save(wm, tmp_path / "partial", state=state))
    bad = _save(wm, tmp_path / "corrupt")
    (bad / "model.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(CheckpointError, match="unreadable weights|contents do not match the sha256"):
        WorldModel.from_checkpoint(bad)


def test_metric_helpers():
    x = torch.rand(2, 3, 3, 16, 16)
    assert torch.isinf(psnr(x, x)).logical_not().all() and (psnr(x, x) > 90).all()
    assert torch.allclose(ssim(x, x), torch.ones(2, 3), atol=1e-4) and (ssim(x, torch.rand_like(x)) < 0.5).all()
    rng = np.random.default_rng(0)
    a = rng.normal(size=(200, 4))
    assert frechet_distance(a, a) == pytest.approx(0, abs=1e-6)
    assert frechet_distance(a, a + 3.0) == pytest.approx(36.0, rel=1e-6)
    scenes = synthetic_scenes(6)
    for i, j in enumerate(swap_partners(scenes)):
        assert i != j and (scenes[i].command != scenes[j].command or len({s.command for s in scenes}) == 1)


def test_vae_stage1_generate_end_to_end(tmp_path):
    from coworld_rl.checkpoint import load_checkpoint
    from coworld_rl.pretrain import generate, stage1, vae
    from coworld_rl.runlog import read_metrics

    data = write_synthetic_data(tmp_path / "data", n_train=16, n_test=6, image_size=32, n_val=4)
    out = tmp_path / "run"
    arch = ["--vae.base-dim", "4", "--vae.z-dim", "4"]
    assert (
        vae.main(
            [
                "--data",
                str(data),
                "--out",
                str(out),
                "--optim.steps",
                "2",
                "--optim.batch-size",
                "4",
                "--eval-frames",
                "8",
                "--vae.image-size",
                "32",
                *arch,
            ]
        )
        == 0
    )
    dit = [
        "--model.dit.num-layers",
        "1",
        "--model.dit.num-heads",
        "2",
        "--model.dit.head-dim",
        "16",
        "--model.dit.ffn-dim",
        "32",
    ]
    args = [
        "--data",
        str(data),
        "--out",
        str(out),
        "--optim.steps",
        "4",
        "--optim.batch-size",
        "4",
        "--optim.log-every",
        "2",
        "--eval-scenes",
        "6",
        "--eval-every",
        "0",
        "--text-cache",
        str(tmp_path / "tc"),
        *dit,
    ]
    assert stage1.main(args) == 0
    run = out / "stage1"
    ck = load_checkpoint(run / "checkpoint", stage="stage1")
    assert ck.meta["step"] == 4 and ck.meta["parent"].endswith("vae/checkpoint")
    assert [r["step"] for r in read_metrics(run) if "loss_flow" in r] == [2, 4]
    # held-out metrics during training come from val, never test
    assert any("eval/val_flow" in r for r in read_metrics(run)) and any(
        "eval/val_psnr" in r for r in read_metrics(out / "vae")
    )
    assert not any("test" in k for r in [*read_metrics(run), *read_metrics(out / "vae")] for k in r)
    m = json.loads((run / "metrics.json").read_text())["test"]
    assert len(m["true"]["psnr_per_step"]) == 8 and np.isfinite(m["fd_vae"]) and np.isfinite(m["fd_vae_swapped"])
    wm = WorldModel.from_checkpoint(run)
    assert wm.cond_dim == 384 and wm.latent_std.ne(1).any()  # the normaliser was estimated and saved
    # the raw training latents are cached, keyed by the VAE's weights: Stage 2 takes them as its own
    import copy
    import types

    from coworld_rl.data import collate, load_scenes
    from coworld_rl.models.vlm import Stage2Model

    train = load_scenes(data, "train", "all")
    cached = stage1.cached_latents(run, wm.vae)
    assert set(cached) == {s.scene_id for s in train} and (run / stage1.LATENTS).is_file()
    batch = collate(train[:3])
    own = Stage2Model.latents(types.SimpleNamespace(world_model=wm, _latents={}), batch)  # Stage 2 encoding itself
    reuse = types.SimpleNamespace(world_model=wm, _latents={})
    assert Stage2Model.add_latents(reuse, cached) == len(train)
    for a, b in zip(Stage2Model.latents(reuse, batch), own):  # the VAE's convolutions round by batch size
        torch.testing.assert_close(a, b, atol=1e-5, rtol=0)
    other = copy.deepcopy(wm.vae)
    with torch.no_grad():
        next(other.parameters()).add_(1e-3)
    assert stage1.cached_latents(run, other) == {}  # another VAE: the cache is not used
    # quickstart's two lanes: the text cache filled first, training, then the test rows on their own
    import shutil

    out2 = tmp_path / "run2"
    shutil.copytree(out / "vae", out2 / "vae")
    args2 = [a.replace(str(out), str(out2)).replace(str(tmp_path / "tc"), str(tmp_path / "tc2")) for a in args]
    assert stage1.warm_text(args2) == 0
    train2, val2, _ = stage1._splits(stage1.cli(stage1.PRESETS, args2))
    assert len(list((tmp_path / "tc2").glob("*.safetensors"))) == len(
        {stage1.scene_prompt(s) for s in [*train2, *val2]}
    )
    assert stage1.train_main(args2) == 0
    assert "test" not in json.loads((out2 / "stage1" / "metrics.json").read_text())
    assert stage1.metrics_main(args2) == 0
    m2 = json.loads((out2 / "stage1" / "metrics.json").read_text())["test"]
    assert m2["fd_vae"] == pytest.approx(m["fd_vae"], rel=1e-4) and m2["true"]["psnr"] == pytest.approx(
        m["true"]["psnr"], rel=1e-4
    )
    for k, v in load_checkpoint(run / "checkpoint").state_dict.items():
        torch.testing.assert_close(load_checkpoint(out2 / "stage1" / "checkpoint").state_dict[k], v, atol=1e-6, rtol=0)
    # a longer run resumes from step 4
    assert stage1.main([*args[:5], "6", *args[6:]]) == 0
    assert load_checkpoint(run / "checkpoint").meta["step"] == 6
    assert (
        generate.main(
            [
                "--ckpt",
                str(run),
                "--data",
                str(data),
                "--out",
                str(tmp_path / "gen"),
                "--n-scenes",
                "2",
                "--steps",
                "2",
                "--text-cache",
                str(tmp_path / "tc"),
            ]
        )
        == 0
    )
    assert len(list((tmp_path / "gen").glob("*.png"))) == 2 and len(list((tmp_path / "gen").glob("*.gif"))) == 2


def test_vae_training_decode_matches_diffusers_without_clamp(wm):
    from coworld_rl.pretrain.vae import VAEModule, decode_unclamped

    z = 3 * torch.randn(2, 4, 1, 4, 4)
    out = decode_unclamped(wm.vae, z)
    assert torch.allclose(out.clamp(-1, 1), wm.vae.decode(z).sample, atol=1e-6)
    # a black frame (exactly -1) still passes gradients into the decoder
    vae = WorldModel(tiny_cfg()).vae.requires_grad_(True)
    loss = VAEModule(vae).loss(torch.zeros(2, 3, 32, 32, dtype=torch.uint8), 1e-4)
    (loss["loss_l1"] + loss["loss_mse"]).backward()
    assert sum(float(p.grad.abs().sum()) for p in vae.parameters() if p.grad is not None) > 0


def test_missing_pretrained_wan_vae_is_a_clear_error(tmp_path):
    from coworld_rl.models.wm import build_vae

    with pytest.raises(FileNotFoundError, match="cannot load a Wan VAE there"):
        build_vae(VAEConfig(pretrained=str(tmp_path)))  # an existing folder without a VAE: no hub access
