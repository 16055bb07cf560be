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


def tiny_planner():
    """A random-weight tiny HMEF on the real tiny Stage 2 VLM and teachers (bench/hmef.py's stand-in):
    the frozen models whose batched features must equal their batch-of-one features. (The fake VLM
    of the Stage 3 tests is not row-exact by design: its context length depends on the batch size.)"""
    from coworld_rl.data import collate
    from coworld_rl.models.teachers import Teachers, TeachersConfig
    from coworld_rl.models.vlm import VLMConfig, batch_prompts, build_vlm
    from coworld_rl.testing import synthetic_scenes

    torch.manual_seed(0)
    batch = collate(synthetic_scenes(4, image_size=64))
    vlm, teachers = build_vlm(VLMConfig(), batch_prompts(batch)).eval(), Teachers(TeachersConfig()).eval()
    model = H.HMEF(H.tiny(), H.input_dims(H.compute_features(vlm, teachers, batch)))
    model.normalizer.fit(batch.future)
    return H.HMEFPlanner(model.eval(), vlm, teachers)


def test_batched_eval_rows_equal_the_serial_driver():
    """``eval --closed-loop``'s rows: the one-episode driver (``--batch 1``) and the lockstep driver,
    with slots refilled as episodes end (batch 3) and every episode at once (batch 32)."""
    from coworld_rl.eval import closed_loop as cl
    from coworld_rl.eval.episodes import episodes, hmef_planner
    from coworld_rl.models.hmef.features import clear_feature_memo

    drive = cl.planner_driver(tiny_planner())
    assert hmef_planner(drive) is not None  # the one-forward-pass path is taken
    cfg = cl.ClosedLoopConfig(episodes=2, families=("highway", "roundabout"), horizon_s=2.0, batch=1)
    refs = {(f, v, s): cl.expert_progress(f, v, s, 2.0) for f, v, s in cl.episode_plan(cfg)}
    tasks = [(f, v, s, 2.0, refs[(f, v, s)], {}) for f, v, s in cl.episode_plan(cfg)]
    clear_feature_memo()  # every run computes its own frozen features, none comes from the memo
    serial = [cl.run_episode(drive, f, v, s, h, ref) for f, v, s, h, ref, _ in tasks]
    assert len({r["return"] for r in serial}) == len(serial)  # the episodes differ
    for batch in (3, 32):
        clear_feature_memo()
        rows = [row for _, row, _ in episodes(drive, tasks, batch)]
        assert rows == serial, batch
    with pytest.raises(ValueError, match="batch"):
        dataclasses.replace(cfg, batch=0)
