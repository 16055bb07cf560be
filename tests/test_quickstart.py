"""The quickstart wires every step with flags that step's own CLI accepts, and builds its table."""

import importlib
import json

import pytest

from coworld_rl.config import cli
from coworld_rl.quickstart import QuickstartConfig, _argv, results_table, tiny


@pytest.mark.parametrize("step", ["collect", "vae", "stage1", "teachers", "stage2", "stage3", "rl"])
def test_step_flags_parse_with_the_steps_own_cli(step, tmp_path):
    cfg = tiny()
    cfg.data, cfg.out = tmp_path / "d", tmp_path / "r"
    target, argv = _argv(cfg, step)
    module = importlib.import_module(target.split(":")[0])
    parsed = cli({"tiny": module.tiny, "full": module.full}, argv)
    assert str(parsed.out) == str(cfg.data if step == "collect" else cfg.out)
    if step != "collect":
        assert str(parsed.data) == str(cfg.data)


def test_results_table_reads_eval_summaries(tmp_path):
    keys = ["nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms", "lk", "hc", "ec", "epdms"]
    for folder, v in (("log-replay", 0.95), ("constant-velocity", 0.3), ("sb3-ppo", 0.2)):
        d = tmp_path / "eval" / folder
        d.mkdir(parents=True)
        (d / "summary.json").write_text(json.dumps({"count": 7, "overall": {k: v for k in keys}}))
    text, found = results_table(tmp_path)
    assert "| Log replay (human) | 95.0 | 95.0 |" in text and "| Constant velocity | 30.0 |" in text
    assert "| SB3 PPO (from scratch) | 20.0 |" in text  # a baseline trained into the run gets its row
    assert "(7 scenes)" in text and set(found) == {"Log replay (human)", "Constant velocity", "SB3 PPO (from scratch)"}


def test_unknown_step_is_rejected():
    with pytest.raises(ValueError, match="unknown step"):
        QuickstartConfig(steps=("collect", "train-everything"))


def test_plots_step_draws_the_run_and_tensorboard_flag_sets_the_env(tmp_path, monkeypatch):
    import os

    from coworld_rl.quickstart import run
    from coworld_rl.runlog import TENSORBOARD_ENV, MetricsLogger

    monkeypatch.delenv(TENSORBOARD_ENV, raising=False)
    out = tmp_path / "r"
    with MetricsLogger(out / "stage3", tensorboard=False) as log:
        log.log(1, loss=1.0)
        log.log(2, loss=0.5)
    d = out / "eval" / "pdm-closed"
    d.mkdir(parents=True)
    keys = ["nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms", "lk", "hc", "ec", "epdms"]
    (d / "summary.json").write_text(json.dumps({"count": 2, "overall": {k: 0.9 for k in keys}}))
    cfg = QuickstartConfig(data=tmp_path / "missing-data", out=out, steps=("plots",), tensorboard=True)
    run(cfg)
    assert os.environ[TENSORBOARD_ENV] == "1"
    assert (out / "plots" / "curves_stage3.png").is_file() and (out / "plots" / "results.png").is_file()
    res = json.loads((out / "results.json").read_text())
    assert set(res["step_seconds"]) == {"plots"} and "plots" in res["load_average"]
    assert "PDM-Closed-style" in (out / "results.md").read_text()
