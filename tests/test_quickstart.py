"""The quickstart builds every step's config as that step's own CLI would, and builds its table."""

import json

import pytest

from coworld_rl.checkpoint import to_jsonable
from coworld_rl.config import cli
from coworld_rl.eval.tables import results_table
from coworld_rl.quickstart import JOBS, QuickstartConfig, step_config, tiny


def _old_argv(cfg, step):
    """The flags quickstart passed each step's command line before it built the configs itself."""
    d, o = str(cfg.data), str(cfg.out)
    common = ["--preset", cfg.preset, "--data", d, "--out", o, "--device", cfg.device]
    return {
        "collect": ["--preset", cfg.preset, "--out", d],
        "vae": common,
        "stage1": common + ["--vae", f"{o}/vae"],
        "teachers": common,
        "stage2": common + ["--teachers", f"{o}/teachers", "--stage1", f"{o}/stage1"],
        "stage3": common + ["--stage2", f"{o}/stage2", "--teachers", f"{o}/teachers"],
        "rl": common + ["--stage3", f"{o}/stage3"],
    }[step] + cfg.extra.get(step, [])


@pytest.mark.parametrize("step", ["collect", "vae", "stage1", "teachers", "stage2", "stage3", "rl"])
def test_step_configs_equal_the_steps_own_cli_on_the_same_flags(step, tmp_path):
    cfg = tiny()
    cfg.data, cfg.out = tmp_path / "d", tmp_path / "r"
    cfg.extra = {"rl": ["--iterations", "3"], "stage3": ["--optim.steps", "7"]}
    module = JOBS[step]
    built = step_config(cfg, step)
    parsed = cli(module.PRESETS, _old_argv(cfg, step))
    assert type(built) is type(parsed) and to_jsonable(built) == to_jsonable(parsed)
    assert str(built.out) == str(cfg.data if step == "collect" else cfg.out)
    if step != "collect":
        assert str(built.data) == str(cfg.data)
    assert callable(module.run)


def test_eval_step_config_equals_the_eval_cli_on_the_same_flags(tmp_path):
    cfg = tiny()
    cfg.data, cfg.out, cfg.extra = tmp_path / "d", tmp_path / "r", {"eval": ["--batch-size", "8"]}
    spec, out = str(cfg.out / "stage3"), str(cfg.out / "eval" / "stage3")
    built = step_config(cfg, "eval", planner=spec, out=out)
    flags = ["--preset", "tiny", "--planner", spec, "--data", str(cfg.data), "--split", "test", "--out", out]
    parsed = cli(JOBS["eval"].PRESETS, flags + ["--device", cfg.device, "--batch-size", "8"])
    assert to_jsonable(built) == to_jsonable(parsed) and built.batch_size == 8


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


def test_second_lane_runs_the_baselines_in_its_own_process_with_the_same_rows(tmp_path):
    from coworld_rl.data import write_manifest, write_shard
    from coworld_rl.quickstart import run
    from coworld_rl.rewards import metric_cache
    from coworld_rl.testing import synthetic_scenes

    data = tmp_path / "data"
    data.mkdir()
    scenes = metric_cache(synthetic_scenes(4, seed=3, split="test"))
    sha = write_shard(data / "test-00000.npz", scenes)
    write_manifest(
        data,
        {
            "shards": [{"file": "test-00000.npz", "split": "test", "count": 4, "sha256": sha}],
            "challenging": {"scene_ids": {"test": [s.scene_id for s in scenes]}},
        },
    )
    rows = {}
    for lanes in (1, 2):
        out = tmp_path / f"lanes{lanes}"
        run(QuickstartConfig(data=data, out=out, steps=("baselines", "plots"), lanes=lanes))
        res = json.loads((out / "results.json").read_text())
        assert res["lanes"] == lanes and set(res["step_seconds"]) == {"baselines", "plots"}
        rows[lanes] = res["rows"]
        log = out / "quickstart-lane2.log"
        assert log.is_file() == (lanes == 2)
        if lanes == 2:  # the lane's output went to its log, not to this process
            assert "=== quickstart: baselines ===" in log.read_text()
    assert rows[1] == rows[2] and "Log replay (human) †" in rows[2]


def test_second_lane_takes_only_one_thread_tasks_and_starts_each_after_what_it_reads():
    from coworld_rl.quickstart import LANE2, ORDER2, STEPS

    assert sorted(ORDER2) == sorted(s for s in STEPS if s != "baselines")
    for task, after in LANE2:  # what each task reads is done by the time it starts
        reads = {"text": "collect", "collect-test": "collect", "stage1-metrics": "stage1", "baselines": "collect"}[task]
        assert ORDER2.index(after) >= ORDER2.index(reads)
        assert ORDER2.index(after) < ORDER2.index("stage3")  # and it ends before the two-thread steps
    lane2 = [task for task, _ in LANE2]  # one process runs them in order: the test split before its readers
    assert lane2.index("collect-test") < min(lane2.index("stage1-metrics"), lane2.index("baselines"))
    with pytest.raises(ValueError, match="lanes must be 1 or 2"):
        QuickstartConfig(lanes=3)


def test_a_steps_thread_count_does_not_leak_into_the_next(tmp_path, monkeypatch):
    import torch

    from coworld_rl import quickstart

    seen = {}

    def fake_step(cfg, step):
        seen[step] = torch.get_num_threads()
        if step == "teachers":
            torch.set_num_threads(1)  # as pretrain teachers and stage2 do

    before = torch.get_num_threads()
    monkeypatch.setattr(quickstart, "_step", fake_step)
    monkeypatch.setattr(quickstart, "results_table", lambda out: ("", {}))
    try:
        torch.set_num_threads(2)
        quickstart.run(QuickstartConfig(out=tmp_path / "r", steps=("teachers", "stage3"), lanes=1))
        assert seen == {"teachers": 2, "stage3": 2}
    finally:
        torch.set_num_threads(before)


def test_second_lane_collects_the_test_split_into_the_same_data(tmp_path):
    from coworld_rl.data import read_manifest
    from coworld_rl.quickstart import run

    small = [
        "--scenes",
        "2",
        "--val-scenes",
        "1",
        "--test-scenes",
        "2",
        "--episodes-per-shard",
        "1",
        "--no-filter",
        "--no-progress",
        "--cut.render.image-size",
        "16",
    ]
    shards = {}
    for lanes in (1, 2):
        data, out = tmp_path / f"d{lanes}", tmp_path / f"r{lanes}"
        run(QuickstartConfig(data=data, out=out, steps=("collect",), lanes=lanes, extra={"collect": small}))
        m = read_manifest(data)
        assert m["complete"] and m["pending"] == [] and m["counts"]["test"] >= 2
        shards[lanes] = [(s["file"], s["sha256"]) for s in m["shards"]]
        res = json.loads((out / "results.json").read_text())
        assert set(res["step_seconds"]) == ({"collect"} if lanes == 1 else {"collect", "collect-test"})
    assert shards[1] == shards[2]
    assert "=== quickstart: collect-test ===" in (tmp_path / "r2" / "quickstart-lane2.log").read_text()


def test_closed_loop_step_drives_the_references_and_appends_its_table(tmp_path):
    """The main job's closed-loop step: the three references (no learned run trained here), their
    rows in ``OUT/eval/closed-loop`` and the table appended to ``results.md``."""
    from coworld_rl.quickstart import STEPS, run

    assert STEPS.index("eval") < STEPS.index("closed-loop") < STEPS.index("plots")
    out = tmp_path / "r"
    small = ["--episodes", "1", "--horizon-s", "1.5", "--families", "highway"]
    cfg = QuickstartConfig(data=tmp_path / "d", out=out, steps=("closed-loop",), lanes=1, extra={"closed-loop": small})
    run(cfg)
    done = sorted(p.parent.name for p in (out / "eval" / "closed-loop").glob("*/closed_loop.json"))
    assert done == ["constant-velocity", "log-replay", "pdm-closed"]
    text = (out / "results.md").read_text()
    assert "Closed loop: 1 episodes per family" in text and "| pdm-closed | all | 1 |" in text
