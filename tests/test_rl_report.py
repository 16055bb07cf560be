"""Multi-seed RL report: paired, episode-clustered bootstrap of the per-scene PDMS difference."""

from __future__ import annotations

import json

import numpy as np
import pytest

from coworld_rl.rl.report import load_run, main, paired_difference, seed_report


def _run(before, after, seeds):
    def rows(v):
        return [
            {
                "pdms": float(x),
                "nc": 1.0,
                "dac": 1.0,
                "ddc": 1.0,
                "ttc": 1.0,
                "ep": float(x),
                "comfort": 1.0,
                "epdms": float(x),
            }
            for x in v
        ]

    return {
        "scene_id": [f"s{i}" for i in range(len(before))],
        "seed": list(seeds),
        "before": rows(before),
        "after": rows(after),
    }


def test_paired_difference_interval():
    rng = np.random.default_rng(0)
    before = rng.uniform(0.3, 1.0, 200)
    shifted = paired_difference(before, before + 0.05, clusters=range(200))
    assert (
        shifted["mean"] == pytest.approx(0.05)
        and shifted["lo"] == pytest.approx(0.05)
        and shifted["positive_fraction"] == 1
    )
    noisy = paired_difference(before, before + 0.02 + rng.normal(0, 0.1, 200), clusters=np.arange(200) // 4)
    assert noisy["lo"] < noisy["mean"] < noisy["hi"] and noisy["hi"] - noisy["lo"] > 0.01
    null = paired_difference(before, before + rng.normal(0, 0.1, 200), clusters=range(200))
    assert null["lo"] < 0 < null["hi"]
    with pytest.raises(ValueError, match="one length"):
        paired_difference([1.0, 2.0], [1.0], clusters=[0, 1])


def test_seed_report_and_cli(tmp_path, capsys):
    before = np.linspace(0.4, 0.9, 30)
    runs = [_run(before, before + d, [i // 3 for i in range(30)]) for d in (0.02, 0.03, 0.04)]
    rep = seed_report(runs)
    m = rep["metrics"]["pdms"]
    assert m["before"] == pytest.approx(before.mean()) and m["after_mean"] == pytest.approx(before.mean() + 0.03)
    assert m["after_std"] == pytest.approx(0.01) and rep["pdms_difference"]["mean"] == pytest.approx(0.03)
    assert [round(s["mean"], 6) for s in rep["pdms_difference_per_seed"]] == [0.02, 0.03, 0.04]
    for i, r in enumerate(runs):
        (tmp_path / f"r{i}" / "rl").mkdir(parents=True)
        (tmp_path / f"r{i}" / "rl" / "per_scene.json").write_text(json.dumps(r))
    assert load_run(tmp_path / "r0")["scene_id"][0] == "s0"
    main([str(tmp_path / f"r{i}") for i in range(3)] + ["--out", str(tmp_path / "rep.json")])
    assert "+3.00" in capsys.readouterr().out and json.loads((tmp_path / "rep.json").read_text())["seeds"] == 3
    bad = dict(runs[1], scene_id=[f"x{i}" for i in range(30)])
    with pytest.raises(ValueError, match="other scenes"):
        seed_report([runs[0], bad])
