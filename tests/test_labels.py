"""DAgger labels every k-th state (PlanningEnv's label_every): the labelled states get the exact
label, the others an all-NaN plan that the DAgger term and its dataset leave out."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).parent))
from test_hmef import fake_features, make_model  # noqa: E402

from coworld_rl.envs.planning import PlanningEnv  # noqa: E402

KW = {"family": "highway", "variant": "cut_in", "horizon_s": 3.0, "expert_labels": True}


def _labels(**kw) -> list[np.ndarray]:
    env = PlanningEnv(**KW, **kw)
    obs, info = env.reset(seed=5_000_001)
    out = [info["expert_plan"]]
    for _ in range(6):
        v = float(np.hypot(*obs["velocity"]))
        plan = np.zeros((8, 3), np.float32)
        plan[:, 0] = v * np.arange(1, 9) * 0.5
        obs, _, term, trunc, info = env.step(plan)
        out.append(info["expert_plan"])
        if term or trunc:
            break
    return out


def test_label_every_k_labels_exactly_the_kth_states():
    every, third = _labels(), _labels(label_every=3)
    assert len(every) == len(third) == 7
    for i, (a, b) in enumerate(zip(every, third)):
        if i % 3 == 0:
            assert np.isfinite(a).all() and np.array_equal(a, b), i
        else:
            assert b.shape == (8, 3) and np.isnan(b).all(), i
    with pytest.raises(ValueError, match="label_every"):
        PlanningEnv(**KW, label_every=0)


def test_dagger_term_and_dataset_skip_unlabelled_states():
    from coworld_rl.models import hmef as H
    from coworld_rl.rl.dagger import LABEL_KEY, aggregate
    from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig
    from coworld_rl.rl.value import ClosedLoopPPOLoss, ValueHead

    feats = fake_features(6)
    policy = FlowSDEPolicy(H.HMEFPlanner(make_model(feats), steps=4), SDEConfig(steps=4))
    loss = ClosedLoopPPOLoss(policy, ValueHead(policy.actor.dims), dagger_coef=0.5)
    plans = torch.randn(6, 8, 3) * 3
    plans[[1, 4]] = float("nan")
    td = TensorDict({"features": TensorDict(feats.tensors(), [6]), LABEL_KEY: plans}, [6])
    keep = torch.tensor([0, 2, 3, 5])
    torch.manual_seed(0)
    masked = loss.dagger_terms(td)
    torch.manual_seed(0)
    subset = loss.dagger_terms(td[keep])
    assert torch.isfinite(masked["loss_dagger"]) and torch.equal(masked["loss_dagger"], subset["loss_dagger"])
    none = loss.dagger_terms(td[torch.tensor([1, 4])])
    assert float(none["loss_dagger"]) == 0.0
    replay = aggregate(aggregate(None, td), td)
    assert replay.batch_size == (8,) and torch.isfinite(replay[LABEL_KEY]).all()
