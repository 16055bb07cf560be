"""Closed-loop evaluation: the expected collision of a trivial planner, the score, the command."""

from __future__ import annotations

import json

import pytest

from coworld_rl.eval import closed_loop as cl

BRAKING_SEED = 10_000_000
"""A test seed whose leader brakes hard early (constant velocity hits it within 3 s; the expert brakes in time)."""


def test_constant_velocity_collides_with_a_braking_leader_the_expert_does_not():
    _, cv, privileged = cl.make_driver("constant-velocity")
    assert not privileged
    ref = cl.expert_progress("highway", "braking_leader", BRAKING_SEED, horizon_s=4.0)
    assert not ref["crashed"]
    row = cl.run_episode(cv, "highway", "braking_leader", BRAKING_SEED, horizon_s=4.0, reference=ref)
    assert row["collision"] and row["at_fault"] and row["steps"] < 8
    assert row["score"] == 0.0 and ref["progress"] > 0


def test_episode_score_gates_and_weights():
    row = {"at_fault": False, "offroad": False, "completion": 1.0, "ttc": 1.0, "comfort": 0.5}
    assert cl.episode_score(row) == pytest.approx((5 + 5 + 1) / 12)
    assert cl.episode_score(dict(row, at_fault=True)) == 0.0
    assert cl.episode_score(dict(row, offroad=True)) == 0.0


def test_eval_closed_loop_command_writes_json_and_table(tmp_path):
    from coworld_rl.eval.evaluate import main

    out = tmp_path / "cl"
    assert main(["--closed-loop", "--planner", "constant-velocity", "--episodes", "1", "--families", "highway",
                 "--horizon-s", "1.0", "--out", str(out), "--no-progress"]) == 0
    res = json.loads((out / "closed_loop.json").read_text())
    assert res["planner"] == "constant-velocity" and res["overall"]["episodes"] == 1
    ep = res["episodes"][0]
    assert ep["family"] == "highway" and ep["seed"] == 10_000_000 and ep["steps"] == 2
    assert set(cl.SUMMARY_KEYS) <= set(res["by_scenario"]["highway"])
    assert "| constant-velocity | all | 1 |" in (out / "closed_loop.md").read_text()


def test_config_errors():
    with pytest.raises(ValueError, match="episodes"):
        cl.ClosedLoopConfig(episodes=0)
    with pytest.raises(ValueError, match="families"):
        cl.ClosedLoopConfig(families=("mars",))
