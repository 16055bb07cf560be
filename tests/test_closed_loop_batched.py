"""The batched closed-loop driver: HMEF plans every row as a batch of one would (row_exact), and
``eval --closed-loop`` gives the serial driver's rows, to the bit, with episodes in lockstep."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_hmef import fake_features, make_model  # noqa: E402

from coworld_rl.models import hmef as H  # noqa: E402
from coworld_rl.models.hmef.model import row_exact  # noqa: E402


@pytest.mark.parametrize("chain", ["shared", "per_expert"])
def test_row_exact_hmef_plans_each_row_as_a_batch_of_one(chain):
    feats = fake_features(6, seed=3)
    model = make_model(feats, chain=chain).eval()
    noise = torch.randn(6, *model.noise_shape(), generator=torch.Generator().manual_seed(0))
    rows = [
        model.sample_from_condition(
            model.encode_condition(H.concat_features([feats.index(slice(i, i + 1))])), noise[i : i + 1]
        )[0]
        for i in range(6)
    ]
    with row_exact(model):
        batched, _ = model.sample_from_condition(model.encode_condition(feats), noise)
        tau = torch.rand(6)  # per-row τ (training's draw): row by row
        x0 = model.predict_x0(noise if chain == "shared" else noise[:, 0], tau, model.encode_condition(feats))
    assert not model.row_exact  # restored on exit
    for i in range(6):
        assert torch.equal(batched[i], rows[i][0]), i
        one = model.predict_x0(
            (noise if chain == "shared" else noise[:, 0])[i : i + 1],
            tau[i : i + 1],
            model.encode_condition(H.concat_features([feats.index(slice(i, i + 1))])),
        )
        assert torch.equal(x0[i], one[0]), i
    # outside the block the plain batched ops run, equal to within float32 rounding
    plain, _ = model.sample_from_condition(model.encode_condition(feats), noise)
    torch.testing.assert_close(plain, batched)


def test_batched_eval_rows_equal_the_serial_driver(tmp_path, monkeypatch):
    from test_stage3 import train_fake_stage3

    from coworld_rl.eval import closed_loop as cl
    from coworld_rl.testing import synthetic_scenes

    train = synthetic_scenes(16, seed=1, image_size=16)
    test = [s.replace(split="test") for s in synthetic_scenes(4, seed=2, image_size=16)]
    train_fake_stage3(tmp_path, monkeypatch, train, test, steps=2)
    ckpt = str(tmp_path / "runs" / "stage3")
    cfg = cl.ClosedLoopConfig(
        planner=ckpt, episodes=3, families=("highway", "merge"), horizon_s=2.0, progress=False, batch=1
    )
    refs: dict = {}
    serial = cl.evaluate(ckpt, cfg, refs)
    from coworld_rl.eval.batched import hmef_planner

    assert hmef_planner(cl.make_driver(ckpt)[1]) is not None  # the one-forward-pass path is taken
    for batch in (4, 32):  # slots refilled as episodes end / every episode at once
        batched = cl.evaluate(ckpt, dataclasses.replace(cfg, batch=batch), dict(refs))
        assert batched["episodes"] == serial["episodes"]
        assert batched["overall"] == serial["overall"]
    with pytest.raises(ValueError, match="batch"):
        dataclasses.replace(cfg, batch=0)
