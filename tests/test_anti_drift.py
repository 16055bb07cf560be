"""Stage 3 anti-drift options: ego history / state dropout, no history, copycat loss weights."""

from __future__ import annotations

import copy

import pytest
import torch

from coworld_rl.models import hmef as H
from pretrain.stage3 import copycat_weights, feature_batches
from tests.test_hmef import fake_features, make_model


def _step(model, feats, future, seed=0, **loss_kw):
    """One seeded Adam step; returns the loss parts and the updated weights."""
    torch.manual_seed(seed)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    model.train()
    out = model.loss(feats, future, generator=torch.Generator().manual_seed(seed), **loss_kw)
    (out["loss_diff"] + out["loss_fusion"]).backward()
    opt.step()
    return out, {k: v.detach().clone() for k, v in model.state_dict().items()}


def _pair(**kw):
    """The same initial weights under the default config and under ``kw``."""
    torch.manual_seed(0)
    base = make_model(dropout=0.1)
    other = copy.deepcopy(base)
    other.cfg = H.HMEFConfig(**{**base.cfg.__dict__, **kw})
    return base, other


def test_zero_dropout_training_step_is_bit_identical_to_the_default():
    feats, future = fake_features(8, seed=1), torch.randn(8, 8, 3) * 5
    base, other = _pair(history_dropout=0.0, state_dropout=0.0, history="full")
    state = torch.random.get_rng_state()
    fresh = copy.deepcopy(base)
    a, wa = _step(base, feats, future)
    b, wb = _step(other, feats, future)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    # no extra random draw: the global stream after a loss with the options at 0 is where it always was
    after = []
    for m in (base, other, make_model(dropout=0.1, history_dropout=0.5)):
        torch.random.set_rng_state(state)
        m.train()
        m.loss(feats, future)
        after.append(torch.rand(1))
    assert torch.equal(after[0], after[1]) and not torch.equal(after[0], after[2])  # the check can fail
    # weight=None and equal weights give the plain mean
    c, _ = _step(fresh, feats, future, weight=torch.ones(8))
    assert torch.allclose(c["loss_diff"], a["loss_diff"], rtol=1e-6)


@pytest.mark.parametrize(
    "kw,field",
    [({"history_dropout": 1.0}, "history"), ({"history": "none"}, "history"), ({"state_dropout": 1.0}, "velocity")],
)
def test_full_dropout_makes_training_output_independent_of_that_input(kw, field):
    feats, future = fake_features(6, seed=2), torch.randn(6, 8, 3) * 5
    _, model = _pair(**kw)
    moved = H.HMEFFeatures(**{**feats.tensors(), field: getattr(feats, field) * 3 + 7})
    model.train()

    def loss(m, f):
        torch.manual_seed(0)  # the attention / MLP dropout masks
        return m.loss(f, future, generator=torch.Generator().manual_seed(4))["loss_diff"]

    x = [loss(model, f) for f in (feats, moved)]
    assert torch.equal(x[0], x[1])
    # the default model does read that input (the test would pass vacuously otherwise)
    base = make_model(dropout=0.0)
    base.train()
    y = [loss(base, f) for f in (feats, moved)]
    assert not torch.equal(y[0], y[1])


def test_history_none_holds_at_inference_and_dropout_only_in_training():
    feats = fake_features(4, seed=3)
    moved = H.HMEFFeatures(**{**feats.tensors(), "history": feats.history + 5})
    _, none = _pair(history="none")
    _, drop = _pair(history_dropout=1.0)
    none.eval()
    drop.eval()
    x = torch.randn(4, 8, 3)
    out = lambda m, f: m.denoise_step(x, 0.3, m.encode_condition(f)).x0_fused  # noqa: E731
    assert torch.equal(out(none, feats), out(none, moved))  # no history, ever
    assert not torch.equal(out(drop, feats), out(drop, moved))  # dropout is a training-time augmentation
    assert drop.drop_ego(feats) is feats
    drop.train()
    half = H.HMEF(H.HMEFConfig(**{**drop.cfg.__dict__, "history_dropout": 0.5}), H.input_dims(feats))
    half.train()
    dropped = half.drop_ego(fake_features(400, seed=5), torch.Generator().manual_seed(0))
    zero = (dropped.history.abs().sum((1, 2)) == 0).float().mean()
    assert 0.4 < float(zero) < 0.6
    with pytest.raises(ValueError, match="HMEFConfig.history"):
        H.HMEFConfig(history="half")
    with pytest.raises(ValueError, match="state_dropout"):
        H.HMEFConfig(state_dropout=1.5)


def test_copycat_weights_favour_scenes_that_leave_constant_velocity():
    t = torch.arange(1, 9).float() * 0.5
    v = torch.tensor([[10.0, 0.0]] * 4)
    straight = torch.stack([10 * t, 0 * t, 0 * t], -1)
    braking = torch.stack([10 * t - 1.0 * t**2, 0 * t, 0 * t], -1)
    turning = torch.stack([10 * t, 0.4 * t**2, 0.05 * t], -1)
    future = torch.stack([straight, straight + 0.01, braking, turning])
    w = copycat_weights(future, v, strength=1.0)
    assert torch.allclose(w.mean(), torch.tensor(1.0)) and w[2] > w[0] and w[3] > w[1] > 0
    assert torch.allclose(copycat_weights(future, v, strength=0.0), torch.ones(4))
    capped = copycat_weights(future, v, strength=10.0, cap=1.0)
    assert capped.max() / capped.min() <= 11.0 + 1e-5
    # the batches carry the weight alongside, in the same shuffled order
    feats = fake_features(4, seed=6)
    ((f, y, wb),) = list(feature_batches(feats, future, 4, seed=0, epoch=0, device="cpu", weight=w))
    order = [int((future == y[i]).all(2).all(1).nonzero()[0]) for i in range(4)]
    assert torch.equal(wb, w[order])


def test_stage3_job_trains_with_every_option_and_the_checkpoint_keeps_them(tmp_path, monkeypatch):
    """The options reach a Stage 3 run end to end: it trains, and the planner loaded from its
    checkpoint has ``history="none"`` (the inference side of the option)."""
    import dataclasses

    from coworld_rl.models.registry import planner_from_checkpoint
    from coworld_rl.pretrain import stage3
    from coworld_rl.testing import synthetic_scenes
    from tests.test_stage3 import FakeTeachers, FakeVLM, _cfg, use_fake_frozen_models, write_data_and_fake_parents

    train, test = synthetic_scenes(40, seed=1), [s.replace(split="test") for s in synthetic_scenes(8, seed=2)]
    data = write_data_and_fake_parents(tmp_path, train, test)
    cfg = _cfg(tmp_path, data, 4)
    model = dataclasses.replace(cfg.model, history="none", history_dropout=0.5, state_dropout=0.75)
    cfg = dataclasses.replace(cfg, model=model, copycat_weight=1.0)
    with pytest.warns(UserWarning):
        summary = stage3.train(cfg, FakeVLM.from_checkpoint(None), FakeTeachers())
    assert summary["step"] == 4 and torch.isfinite(torch.tensor(summary["metrics"]["loss"]))
    use_fake_frozen_models(monkeypatch)
    planner = planner_from_checkpoint(tmp_path / "runs" / "stage3")
    hm = planner.hmef
    assert (hm.cfg.history, hm.cfg.history_dropout, hm.cfg.state_dropout) == ("none", 0.5, 0.75)
    with pytest.raises(ValueError, match="copycat"):
        dataclasses.replace(cfg, copycat_weight=-1.0)
