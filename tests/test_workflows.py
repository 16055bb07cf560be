"""Reward variants, the sweep / ablation statistics and the workflow commands (small fakes, no training)."""

import json

import numpy as np
import pytest
import torch

from coworld_rl.rewards.shaping import VARIANTS, RewardConfig, parse_formula, reward_config, reward_parts


def _parts(n=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    keys = ("nc", "dac", "ddc", "ttc", "ep", "comfort", "lk", "hc", "ec", "ttc_v2", "ep_v2", "epdms")
    p = {k: torch.rand(n, 3, generator=g, dtype=torch.float64) for k in keys}
    p["nc"], p["dac"] = (p["nc"] > 0.3).double(), (p["dac"] > 0.2).double()
    p["pdms"] = p["nc"] * p["dac"] * (5 * p["ep"] + 5 * p["ttc"] + 2 * p["comfort"]) / 12
    return p


def test_pdms_and_epdms_variants_are_the_scorers_aggregates_exactly():
    p = _parts()
    assert torch.equal(reward_parts(p, RewardConfig())["reward"], p["pdms"].float())
    assert torch.equal(reward_parts(p, reward_config("epdms"))["reward"], p["epdms"].float())


def test_pdms_variant_on_the_real_scorer():
    from coworld_rl.rewards import metric_cache, score
    from coworld_rl.testing import synthetic_scenes

    scenes = metric_cache(synthetic_scenes(3))
    traj = torch.stack([torch.from_numpy(s.future) for s in scenes])[:, None].repeat(1, 2, 1, 1).double()
    traj[:, 1, :, 1] += 6.0
    res = score(scenes, traj)
    assert torch.equal(reward_parts(res, reward_config("pdms"))["reward"], res["pdms"].float())
    f = reward_parts(res, reward_config("nc*dac*(5*ep + 5*ttc + 2*comfort)"))["reward"]
    torch.testing.assert_close(f, res["pdms"].float(), atol=1e-6, rtol=0)


@pytest.mark.parametrize("name,expect", [
    ("ep-heavy", lambda p: p["nc"] * p["dac"] * (10 * p["ep"] + 5 * p["ttc"] + 2 * p["comfort"]) / 17),
    ("no-ttc", lambda p: p["nc"] * p["dac"] * (5 * p["ep"] + 2 * p["comfort"]) / 7),
    ("no-comfort", lambda p: p["nc"] * p["dac"] * (p["ep"] + p["ttc"]) / 2),
    ("collision-only", lambda p: p["nc"] * p["dac"]),
    ("progress-only", lambda p: p["nc"] * p["dac"] * p["ep"]),
])
def test_named_variants_on_hand_made_sub_scores(name, expect):
    p = {k: torch.tensor([[1.0, 1.0, 0.0]]) for k in ("nc", "dac", "pdms", "epdms")}
    p.update(ep=torch.tensor([[0.5, 1.0, 1.0]]), ttc=torch.tensor([[0.0, 1.0, 1.0]]), comfort=torch.tensor([[1.0, 0.0, 1.0]]))
    got = reward_parts(p, reward_config(name))["reward"]
    torch.testing.assert_close(got, expect(p), atol=1e-6, rtol=0)
    assert got[0, 2] == 0  # every variant is gated by NC·DAC


def test_user_formula_parsing():
    f = parse_formula(" NC * dac * ( 2*ep + ttc + 0.5lk ) ")
    assert f.gates == ("nc", "dac") and f.weights == (("ep", 2.0), ("ttc", 1.0), ("lk", 0.5))
    assert parse_formula("(ep)").gates == () and parse_formula("nc").weights == ()
    p = _parts()
    torch.testing.assert_close(parse_formula("nc*(3*ep+ttc)")(p), (p["nc"] * (3 * p["ep"] + p["ttc"]) / 4).float())
    for bad, msg in [("nc*speed", "unknown gate"), ("nc*(ep+os.system)", "bad term"), ("nc*(ep+__import__('os'))", "parenthes"), ("(ep)*(ttc)", "at most one"),
                     ("nc**dac", "single"), ("nc*(0*ep)", "must be > 0"), ("", "empty"), ("nc*((ep))", "parenthes")]:
        with pytest.raises(ValueError, match=msg):
            parse_formula(bad)
    with pytest.raises(ValueError, match="formula"):
        RewardConfig(metric="pdms", formula="nc")
    assert set(VARIANTS) >= {"pdms", "epdms", "ep-heavy", "no-ttc", "no-comfort", "collision-only", "progress-only"}
