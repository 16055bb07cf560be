"""`coworld-rl eval` end to end on a tiny synthetic data directory, and the table formatters."""

from __future__ import annotations

import csv
import json

import pytest

from coworld_rl.data import write_manifest, write_shard
from coworld_rl.eval.evaluate import SUMMARY_KEYS, main
from coworld_rl.eval.tables import table1, table2
from coworld_rl.rewards import metric_cache
from coworld_rl.testing import synthetic_scenes


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    scenes = synthetic_scenes(5, seed=9, split="test")
    scenes = metric_cache(scenes[:4]) + scenes[4:]  # the last one lacks the cache: eval computes it
    sha = write_shard(d / "test-00000.npz", scenes)
    write_manifest(
        d,
        {
            "shards": [{"file": "test-00000.npz", "split": "test", "count": len(scenes), "sha256": sha}],
            "challenging": {"scene_ids": {"test": [s.scene_id for s in scenes[1:]]}},
        },
    )
    return d


@pytest.mark.parametrize("planner", ["log-replay", "constant-velocity", "pdm-closed"])
def test_eval_writes_summary_csv_and_tables(data_dir, tmp_path, planner, capsys):
    out = tmp_path / planner
    assert main(["--planner", planner, "--data", str(data_dir), "--split", "test", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary) == {
        "planner",
        "split",
        "count",
        "episodes",
        "privileged",
        "observation",
        "pdms_ci95",
        "epdms_ci95",
        "bootstrap",
        "overall",
        "by_scenario",
    }
    assert summary["planner"] == planner and summary["split"] == "test" and summary["count"] == 4
    assert summary["episodes"] == 4  # synthetic scenes: one per seed
    assert summary["privileged"] == (planner != "constant-velocity")
    assert summary["observation"]["command"] in ("route", "expert_future") and "route_tint" in summary["observation"]
    assert summary["bootstrap"]["resamples"] == 2000 and summary["bootstrap"]["cluster"] == "episode"
    for key in ("pdms", "epdms"):
        lo, hi = summary[f"{key}_ci95"]
        assert lo <= summary["overall"][key] + 1e-9 and summary["overall"][key] <= hi + 1e-9
    assert set(summary["overall"]) == set(SUMMARY_KEYS)
    assert all(0.0 <= v <= 1.0 for v in summary["overall"].values())
    fam = summary["by_scenario"]["highway"]
    assert set(fam) == set(SUMMARY_KEYS) | {"count", "pdms_ci95"} and fam["count"] == 4
    rows = list(csv.DictReader((out / "scenes.csv").open()))
    assert len(rows) == 4 and {"scene_id", "scenario", "seed", "pdms", "epdms"} <= set(rows[0])
    text = (out / "tables.md").read_text()
    assert "| Method | NC | DAC | TTC | Comf. | EP | PDMS |" in text and "EPDMS" in text
    assert ("†" in text) == summary["privileged"] and "episode-clustered bootstrap" in text
    assert "| Method | NC | DAC | TTC | Comf. | EP | PDMS |" in capsys.readouterr().out


def test_eval_subset_all_and_bad_planner(data_dir, tmp_path):
    main(["--planner", "log-replay", "--data", str(data_dir), "--out", str(tmp_path / "all"), "--subset", "all"])
    assert json.loads((tmp_path / "all" / "summary.json").read_text())["count"] == 5
    with pytest.raises(SystemExit):
        main(["--planner", "no-such-planner", "--data", str(data_dir), "--out", str(tmp_path / "x")])


def test_tables_layout_and_scaling():
    row = {"nc": 1.0, "dac": 0.95, "ttc": 0.9, "comfort": 1.0, "ep": 0.8, "pdms": 0.891, "epdms": 0.5}
    t1 = table1([("w/o RL", row), ("w/ RL", dict(row, pdms=0.9))]).splitlines()
    assert t1[0] == "| Method | NC | DAC | TTC | Comf. | EP | PDMS |"
    assert t1[2] == "| w/o RL | 100.0 | 95.0 | 90.0 | 100.0 | 80.0 | 89.1 |"
    assert t1[3].endswith("| 90.0 |")
    t2 = table2([("x", row)]).splitlines()
    assert t2[0].startswith("| Method | NC | DAC | DDC | TL | EP | TTC | LK | HC | EC | EPDMS* | EPDMS |")
    assert "| 100.0 |" in t2[2] and t2[2].endswith("| 50.0 |") and "--" in t2[2]


def test_cluster_bootstrap_widens_with_correlated_episodes():
    """Scenes of one episode share a large episode effect: resampling episodes must give a much
    wider interval than resampling scenes, and both contain the mean; the result is seeded."""
    import numpy as np

    from coworld_rl.stats import cluster_bootstrap_ci

    rng = np.random.default_rng(1)
    episodes = np.repeat(np.arange(20), 30)
    values = rng.normal(0.7, 0.15, 20)[episodes] + rng.normal(0, 0.01, len(episodes))
    lo_c, hi_c = cluster_bootstrap_ci(values, episodes, resamples=1000, seed=0)
    lo_s, hi_s = cluster_bootstrap_ci(values, np.arange(len(values)), resamples=1000, seed=0)
    mean = values.mean()
    assert lo_c < mean < hi_c and lo_s < mean < hi_s
    assert (hi_c - lo_c) > 3 * (hi_s - lo_s)
    assert cluster_bootstrap_ci(values, episodes, resamples=1000, seed=0) == (lo_c, hi_c)
    # uneven episode sizes: the statistic is the per-scene mean (scene-weighted), not a mean of episode means
    v2, c2 = np.array([1.0] * 9 + [0.0]), np.array([0] * 9 + [1])
    lo, hi = cluster_bootstrap_ci(v2, c2, resamples=500, seed=0)
    assert lo == 0.0 and hi == 1.0 and 0.0 <= 0.9 <= hi
    with pytest.raises(ValueError, match="one length"):
        cluster_bootstrap_ci([1.0, 2.0], [0])
