"""Closed-loop evaluation: the expected collision of a trivial planner, the score, the command."""

from __future__ import annotations

import json

import numpy as np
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


def test_planner_driver_gives_every_step_its_own_scene_id():
    """A planner that seeds its noise by scene id (HMEF) must not see one id at every step of
    every episode: ids differ between steps and episodes and repeat when an episode is re-driven."""
    seen = []

    class Recorder:
        def plan(self, batch):
            import torch

            seen.append(batch.scenes[0].scene_id)
            return torch.zeros(1, 8, 3)

    drive = cl.planner_driver(Recorder())
    for seed in (BRAKING_SEED, BRAKING_SEED + 1, BRAKING_SEED):
        cl.run_episode(drive, "highway", "plain", seed, horizon_s=1.0, reference={"progress": 1.0})
    first, second, again = seen[:2], seen[2:4], seen[4:]
    assert len(set(first)) == 2 and not set(first) & set(second) and again == first
    assert not any(str(BRAKING_SEED) in i or "plain" in i for i in seen)  # opaque (issue 31)
    from coworld_rl.sealed import noise_key

    prefix = f"highway-plain-s{BRAKING_SEED}-t"  # the internal id stays on the scorer's side
    ms = [int(noise_key(i)[len(prefix) :]) for i in first]
    assert all(noise_key(i).startswith(prefix) for i in first) and ms[1] - ms[0] == 500  # replanning every 0.5 s


def test_episode_score_gates_and_weights():
    row = {"at_fault": False, "offroad": False, "completion": 1.0, "ttc": 1.0, "comfort": 0.5}
    assert cl.episode_score(row) == pytest.approx((5 + 5 + 1) / 12)
    assert cl.episode_score(dict(row, at_fault=True)) == 0.0
    assert cl.episode_score(dict(row, offroad=True)) == 0.0
    assert cl.episode_score(dict(row, completion=0.1)) == 0.0  # standing still does not pay


def test_eval_closed_loop_command_writes_json_and_table(tmp_path):
    from coworld_rl.eval.evaluate import main

    out = tmp_path / "cl"
    assert (
        main(
            [
                "--closed-loop",
                "--planner",
                "constant-velocity",
                "--episodes",
                "1",
                "--families",
                "highway",
                "--horizon-s",
                "1.0",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    res = json.loads((out / "closed_loop.json").read_text())
    assert res["planner"] == "constant-velocity" and res["overall"]["episodes"] == 1
    ep = res["episodes"][0]
    assert ep["family"] == "highway" and ep["seed"] == 10_000_000 and ep["steps"] == 2
    assert set(cl.SUMMARY_KEYS) <= set(res["by_scenario"]["highway"])
    assert "| constant-velocity | all | 1 |" in (out / "closed_loop.md").read_text()


def test_workers_give_the_same_rows_reruns_reuse_and_against_pairs_episodes(tmp_path, monkeypatch, capsys):
    cfg = cl.ClosedLoopConfig(
        planner="constant-velocity,pdm-closed",
        episodes=2,
        families=("highway",),
        horizon_s=1.0,
        out=str(tmp_path / "a"),
        progress=False,
        against="constant-velocity",
        bootstrap=200,
    )
    serial = cl.run(cfg)
    par = cl.run(cl.ClosedLoopConfig(**{**cfg.__dict__, "out": str(tmp_path / "b"), "workers": 2}))
    for s, p in zip(serial, par):
        assert s["episodes"] == p["episodes"] and s["reference"] == p["reference"]
    ov = serial[1]["overall"]
    assert ov["score_lo"] <= ov["score"] <= ov["score_hi"]
    text = (tmp_path / "a" / "closed_loop.md").read_text()
    assert "pdm-closed - constant-velocity:" in text and "over 2 episodes" in text
    # an env horizon_s override (what `rl --mode closed-loop --env-kwargs '{"horizon_s": 10}'` passes) is the horizon
    short = cl.run(
        cl.ClosedLoopConfig(
            planner="constant-velocity", episodes=1, families=("highway",), out=str(tmp_path / "c"), progress=False
        ),
        horizon_s=1.0,
    )
    assert short[0]["horizon_s"] == 1.0 and short[0]["episodes"][0]["steps"] == 2

    def no_driving(*a, **k):
        raise AssertionError("a finished planner was driven again")

    monkeypatch.setattr(cl, "evaluate", no_driving)
    again = cl.run(cfg)
    assert [r["episodes"] for r in again] == [r["episodes"] for r in serial]
    with pytest.raises(SystemExit, match="--against 'log-replay' is not among"):
        cl.run(cl.ClosedLoopConfig(**{**cfg.__dict__, "against": "log-replay"}))


def test_paired_difference_pairs_by_episode():
    def res(name, scores):
        return {
            "planner": name,
            "episodes": [{"family": "highway", "variant": "v", "seed": i, "score": x} for i, x in enumerate(scores)],
        }

    d = cl.paired_difference(res("a", [0.2, 0.4, 0.6, 0.8]), res("b", [0.3, 0.5, 0.7, 0.9]), reps=200)
    assert d["diff"] == pytest.approx(0.1) and d["lo"] == pytest.approx(0.1) and d["outside"] and d["episodes"] == 4
    with pytest.raises(ValueError, match="no common episode"):
        cl.paired_difference(
            res("a", [0.1]),
            {"planner": "c", "episodes": [{"family": "merge", "variant": "v", "seed": 9, "score": 0.0}]},
        )


def test_config_errors():
    with pytest.raises(ValueError, match="episodes"):
        cl.ClosedLoopConfig(episodes=0)
    with pytest.raises(ValueError, match="families"):
        cl.ClosedLoopConfig(families=("mars",))
    with pytest.raises(ValueError, match="workers"):
        cl.ClosedLoopConfig(workers=0)


def test_sb3_baseline_saves_safetensors_and_plans(tmp_path):
    import numpy as np
    import torch

    from coworld_rl.baselines import sb3
    from coworld_rl.data import collate
    from coworld_rl.envs.planning import PlanningEnv, to_observation
    from coworld_rl.models.registry import planner_from_checkpoint

    cfg = sb3.SB3Config(
        algo="ppo",
        out=tmp_path,
        steps=8,
        n_steps=8,
        batch_size=8,
        hidden=8,
        families=("highway",),
        horizon_s=1.0,
        ckpt_every=4,
        progress=False,
    )
    ckpt = sb3.train(cfg)
    assert (ckpt / "model.safetensors").is_file() and not list(ckpt.glob("*.zip"))
    planner = planner_from_checkpoint(ckpt)
    model, _, meta = sb3.load_model(ckpt)
    assert meta["step"] == 8
    for k, v in model.policy.state_dict().items():
        torch.testing.assert_close(v, planner.model.policy.state_dict()[k])
    obs, _ = PlanningEnv(family="highway", variant="plain", horizon_s=1.0).reset(seed=10_000_001)
    o = to_observation(obs)
    plan = planner.plan(collate([o]))
    assert plan.shape == (1, 8, 3) and torch.isfinite(plan).all()
    # a zero residual is the constant-velocity plan
    cv = sb3.to_plan(np.zeros((1, 24)), np.array([o.speed]))
    np.testing.assert_allclose(cv[0, :, 0], o.speed * np.arange(1, 9) * 0.5, rtol=1e-6)
    # resume: a finished run only re-saves
    assert sb3.train(sb3.SB3Config(**{**cfg.__dict__, "resume": True})) == ckpt


def _result(name, scores, families=("highway",)):
    rows = [
        {"family": families[i % len(families)], "variant": "v", "seed": i, "score": x}
        | {k: 0.0 for k in cl.SUMMARY_KEYS if k != "score"}
        for i, x in enumerate(scores)
    ]
    return {
        "planner": name,
        "privileged": False,
        "episodes_per_family": len(scores),
        "seed_start": 0,
        "horizon_s": 0.0,
        **cl.summarize(rows),
        "episodes": rows,
    }


def test_pooled_seeds_row_and_its_paired_difference():
    rng = np.random.default_rng(0)
    base = _result("base", rng.uniform(0, 0.5, 24), ("highway", "merge"))
    same = [_result(f"s{i}", [r["score"] for r in base["episodes"]], ("highway", "merge")) for i in range(3)]
    # three identical seeds: the same mean, no seed spread, and the single planner's interval exactly
    pooled = cl.pool_seeds("recipe", same, reps=500)
    assert (
        pooled["overall"]["score"] == pytest.approx(base["overall"]["score"]) and pooled["overall"]["score_std"] == 0.0
    )
    assert pooled["overall"]["episodes"] == 24 and pooled["by_scenario"]["merge"]["episodes"] == 12  # per seed
    single = cl.score_interval(base["episodes"], 500)
    assert (pooled["overall"]["score_lo"], pooled["overall"]["score_hi"]) == pytest.approx(
        (single["score_lo"], single["score_hi"])
    )
    # seeds that differ: mean of the seeds, their std, and a wider interval than one seed's
    up = [
        _result(f"s{i}", [r["score"] + d for r in base["episodes"]], ("highway", "merge"))
        for i, d in enumerate((0.0, 0.1, 0.2))
    ]
    p2 = cl.pool_seeds("recipe", up, reps=500)
    assert p2["overall"]["score"] == pytest.approx(base["overall"]["score"] + 0.1)
    assert p2["overall"]["score_std"] == pytest.approx(0.1) and p2["seed_scores"][2] == pytest.approx(
        base["overall"]["score"] + 0.2
    )
    d = cl.paired_difference(base, p2, reps=500)
    assert d["diff"] == pytest.approx(0.1) and d["seeds"] == [1, 3] and d["episodes"] == 24
    # a constant shift per seed: only the seed draw moves it, between the lowest and the highest seed's shift
    assert -1e-12 <= d["lo"] < 0.05 and 0.15 < d["hi"] <= 0.2 + 1e-12
    with pytest.raises(ValueError, match="drove different episodes"):
        cl.pool_seeds("bad", [base, _result("short", [0.1, 0.2])])


def test_run_pools_a_seeds_row(tmp_path):
    cfg = cl.ClosedLoopConfig(
        planner="constant-velocity,cv=constant-velocity+constant-velocity",
        episodes=1,
        families=("highway",),
        out=str(tmp_path),
        progress=False,
        horizon_s=1.0,
        against="constant-velocity",
        bootstrap=200,
    )
    single, pooled = cl.run(cfg)
    assert pooled["planner"] == "cv" and pooled["overall"]["seeds"] == 2 and len(pooled["runs"]) == 2
    assert pooled["overall"]["score"] == pytest.approx(single["overall"]["score"])
    assert (tmp_path / "cv" / "seed1" / "closed_loop.json").is_file() and (
        tmp_path / "cv" / "closed_loop.json"
    ).is_file()
    text = (tmp_path / "closed_loop.md").read_text()
    assert (
        "| cv (2 seeds) | all |" in text
        and "seed1 (constant-velocity)" in text
        and "- cv - constant-velocity: +0.0" in text
    )
    assert "over 1 episodes and 1 vs 2 training seeds" in text
    with pytest.raises(ValueError, match="NAME=RUN_A"):
        cl.planner_rows(cl.ClosedLoopConfig(planner="a/b=x+y"))


def test_both_traffic_modes_give_nr_r_and_the_difference(tmp_path):
    out = tmp_path / "both"
    cfg = cl.ClosedLoopConfig(
        planner="constant-velocity,log-replay",
        episodes=1,
        families=("highway",),
        horizon_s=1.0,
        traffic="both",
        out=str(out),
        progress=False,
        bootstrap=100,
    )
    results = cl.run(cfg)
    for res in results:
        nr = json.loads((out / "non-reactive" / res["planner"] / "closed_loop.json").read_text())
        r = json.loads((out / res["planner"] / "closed_loop.json").read_text())
        assert (r["traffic"], nr["traffic"]) == ("reactive", "non-reactive")
        assert res["non_reactive"]["overall"]["score"] == nr["overall"]["score"]
        assert nr["key"] != r["key"] and nr["reference"] == r["reference"]  # one expert reference
    table = (out / "closed_loop.md").read_text()
    assert "| CL NR | CL R | R − NR |" in table and "both traffic" in table
    row = next(line for line in table.splitlines() if line.startswith("| constant-velocity | all"))
    assert row.count(" / ") == 4  # collision, off-road, completion, step reward as NR / R
    only_nr = cl.run(cl.ClosedLoopConfig(**{**cfg.__dict__, "traffic": "non-reactive", "out": str(tmp_path / "nr")}))
    assert only_nr[0]["overall"] == results[0]["non_reactive"]["overall"]
    assert "CL score" in (tmp_path / "nr" / "closed_loop.md").read_text()
    with pytest.raises(ValueError, match="traffic"):
        cl.ClosedLoopConfig(traffic="nr")
