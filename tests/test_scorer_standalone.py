"""The scorer as a standalone tool: the documented array example, from_arrays == from_scenes,
clear errors, and `coworld-rl score` on stored trajectories (same files as `eval`)."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import torch

import coworld_rl.rewards as rewards
from coworld_rl.data import write_manifest, write_shard
from coworld_rl.rewards import ScoringContext, context_from_arrays, metric_cache, score
from coworld_rl.testing import synthetic_scene, synthetic_scenes


def _docstring_example() -> str:
    lines = rewards.__doc__.split("Example (runs in the tests)::\n", 1)[1].splitlines()
    code = []
    for line in lines:
        if line.strip() and not line.startswith("    "):
            break
        code.append(line[4:])
    return "\n".join(code)


def test_docstring_example_runs_and_scores_as_described(capsys):
    env: dict = {}
    exec(compile(_docstring_example(), "coworld_rl.rewards example", "exec"), env)
    res = env["result"]
    assert res["pdms"].shape == (1, 2)
    assert res["nc"].tolist() == [[0.0, 1.0]]  # the 20 m/s plan hits the 12 m/s car
    assert res["pdms"][0, 1] > 0.9 and res["pdms"][0, 0] == 0.0
    assert 40.0 < float(env["ctx"].reference_progress[0]) < 80.0
    assert torch.equal(res["epdms"], res["epdms_star"])  # no expert plan: the human filter is off
    assert "tensor" in capsys.readouterr().out


def _arrays_of(scenes):
    """The plain arrays of scenes (what a user outside this library would hand over)."""
    st = lambda k: np.stack([getattr(s, k) for s in scenes])  # noqa: E731
    return dict(
        lanes=st("lanes"),
        lane_widths=st("lane_widths"),
        lanes_valid=st("lanes_valid"),
        lane_on_route=st("lane_on_route"),
        lane_on_centerline=st("lane_on_centerline"),
        lane_in_junction=st("lane_in_junction"),
        lane_speed_limit=st("lane_speed_limit"),
        velocity=st("velocity"),
        acceleration=st("acceleration"),
        steering=[s.steering for s in scenes],
        yaw_rate=[s.yaw_rate for s in scenes],
        ego_size=st("ego_size"),
        history=st("history"),
        agents=st("agents"),
        agents_valid=st("agents_valid"),
        agents_velocity=st("agents_velocity"),
        expert=st("future"),
        reference_progress=[s.reference_progress for s in scenes],
        scene_ids=[s.scene_id for s in scenes],
    )


def test_from_arrays_matches_from_scenes():
    scenes = metric_cache(
        [
            synthetic_scene(4, speed=18.0, ego_lane=0, lane_change=1, split="test"),
            synthetic_scene(5, speed=25.0, split="test"),
            synthetic_scene(6, speed=8.0, split="test"),
        ]
    )
    plans = torch.as_tensor(np.stack([s.future for s in scenes]), dtype=torch.float64)[:, None]
    plans = torch.cat(
        [
            plans,
            plans * torch.tensor([0.7, 1.0, 1.0], dtype=torch.float64),
            plans + torch.tensor([0.0, 2.5, 0.0], dtype=torch.float64),
        ],
        1,
    )  # (B, G=3, T, 3)
    a = score(ScoringContext.from_scenes(scenes), plans)
    arrays = _arrays_of(scenes)
    b = score(context_from_arrays(**arrays), plans)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    # derived agent velocities (finite differences) give the same scores on constant-speed traffic
    arrays.pop("agents_velocity")
    c = score(context_from_arrays(**arrays), plans)
    assert torch.equal(a["pdms"], c["pdms"]) and torch.equal(a["epdms"], c["epdms"])


def test_from_arrays_and_score_errors_are_one_line():
    ok = dict(lanes=np.zeros((1, 1, 5, 2)) + np.arange(5.0)[:, None] * [1.0, 0.0], speed=[10.0])
    cases = [
        (dict(ok, lanes=np.zeros((1, 5, 2))), "lanes must have shape (B, L, P, 2)"),
        (dict(ok, agents=np.zeros((1, 40, 2, 5))), "agents must have shape (B=1, S=41, N, 5)"),
        (dict(ok, agents=np.full((1, 41, 1, 5), np.nan)), "agents holds NaN/inf"),
        (dict(ok, lane_widths=np.ones((2, 3))), "lane_widths has shape"),
        (dict(lanes=ok["lanes"]), "pass speed (B,) or velocity (B, 2)"),
        (dict(ok, scene_ids=["a", "b"]), "2 scene_ids for B=1"),
    ]
    for kwargs, msg in cases:
        with pytest.raises(ValueError) as e:
            context_from_arrays(**kwargs)
        assert msg in str(e.value) and "\n" not in str(e.value)
    ctx = context_from_arrays(**ok)
    with pytest.raises(ValueError, match="reference_progress is NaN"):
        score(ctx, torch.zeros(1, 1, 8, 3))
    with pytest.raises(ValueError, match=r"shape \(B, G, T, 3\)"):
        score(ctx, torch.zeros(1, 8, 3), reference_progress=[10.0])
    bad = torch.zeros(1, 1, 8, 3)
    bad[0, 0, 3, 1] = float("inf")
    with pytest.raises(ValueError, match="NaN/inf"):
        score(ctx, bad, reference_progress=[10.0])


# ------------------------------------------------------------------------------------ coworld-rl score
@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    scenes = metric_cache(synthetic_scenes(4, seed=11, split="test"))
    sha = write_shard(d / "test-00000.npz", scenes)
    write_manifest(d, {"shards": [{"file": "test-00000.npz", "split": "test", "count": len(scenes), "sha256": sha}]})
    return d, scenes


def test_score_command_matches_eval_of_the_same_plans(data_dir, tmp_path, capsys):
    from coworld_rl.cli import main as cli_main

    d, scenes = data_dir
    npz = tmp_path / "expert.npz"
    np.savez(npz, scene_ids=np.array([s.scene_id for s in scenes]), trajectories=np.stack([s.future for s in scenes]))
    assert (
        cli_main(
            ["score", "--data", str(d), "--split", "test", "--trajectories", str(npz), "--out", str(tmp_path / "s")]
        )
        == 0
    )
    assert (
        cli_main(
            [
                "eval",
                "--planner",
                "log-replay",
                "--subset",
                "all",
                "--data",
                str(d),
                "--split",
                "test",
                "--out",
                str(tmp_path / "e"),
            ]
        )
        == 0
    )
    s = json.loads((tmp_path / "s" / "summary.json").read_text())
    e = json.loads((tmp_path / "e" / "summary.json").read_text())
    assert s["overall"] == pytest.approx(e["overall"]) and s["count"] == e["count"] == 4 and s["planner"] == "expert"
    with open(tmp_path / "s" / "scenes.csv") as f:
        rows = list(csv.DictReader(f))
    with open(tmp_path / "e" / "scenes.csv") as f:
        assert rows == list(csv.DictReader(f))
    # G candidates per scene: one row each, plus the (B, G) arrays
    trajs = np.stack([s.future for s in scenes])[:, None] * np.array([[[1.0]], [[0.5]]])[None]  # (B, 2, T, 3)
    np.savez(npz, scene_ids=np.array([s.scene_id for s in scenes]), trajectories=trajs)
    assert cli_main(["score", "--data", str(d), "--trajectories", str(npz), "--out", str(tmp_path / "g")]) == 0
    g = json.loads((tmp_path / "g" / "summary.json").read_text())
    assert g["count"] == 8 and g["candidates_per_scene"] == 2
    arr = np.load(tmp_path / "g" / "scores.npz")
    assert arr["pdms"].shape == (4, 2) and np.allclose(arr["pdms"][:, 0], [float(r["pdms"]) for r in rows], atol=1e-6)
    assert (arr["progress"][:, 1] < arr["progress"][:, 0]).all()


@pytest.mark.parametrize(
    "content, msg",
    [
        ({"scene_ids": np.array(["nope"]), "trajectories": np.zeros((1, 8, 3))}, "scene id 'nope' is not in"),
        ({"scene_ids": np.array(["x"]), "trajectories": np.zeros((1, 7, 3))}, "trajectories must have shape"),
        ({"trajectories": np.zeros((1, 8, 3))}, "missing array 'scene_ids'"),
        ({"scene_ids": np.array(["x"]), "trajectories": np.full((1, 8, 3), np.nan)}, "hold NaN/inf"),
    ],
)
def test_score_command_errors(data_dir, tmp_path, content, msg):
    from coworld_rl.eval.score import main

    npz = tmp_path / "bad.npz"
    np.savez(npz, **content)
    with pytest.raises(SystemExit) as e:
        main(["--data", str(data_dir[0]), "--trajectories", str(npz), "--out", str(tmp_path / "o")])
    assert msg in str(e.value) and "\n" not in str(e.value)
