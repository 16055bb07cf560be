"""PNG figures: training curves from metrics.jsonl, bird's-eye views, metric bars, `coworld-rl plot`."""

import json

import numpy as np
import pytest

from coworld_rl.runlog import MetricsLogger


def _png_ok(path, min_bytes=5000):
    from PIL import Image

    assert path.is_file() and path.stat().st_size > min_bytes
    img = np.asarray(Image.open(path).convert("L"))
    assert img.std() > 5  # not a blank canvas


def test_curves_of_a_stage_and_of_rl(tmp_path):
    from coworld_rl.plots.curves import stage_panels, training_curves

    with MetricsLogger(tmp_path / "stage3") as log:
        for s in range(1, 11):
            log.log(s, loss=1 / s, loss_diff=0.8 / s, loss_fused=0.2 / s, lr=1e-3)
        log.log(10, **{"eval/ade": 1.2})
    with MetricsLogger(tmp_path / "rl") as log:
        for it in range(1, 6):
            log.log(
                it,
                **{
                    "rollout/reward": 0.5 + it / 20,
                    "rollout/reward_best_of_g": 0.8,
                    "rollout/pdms": 0.5,
                    "rollout/nc": 0.9,
                    "rollout/ep": 0.6,
                    "train/loss_policy": -0.01,
                    "train/loss_kl": 0.001,
                    "train/approx_kl": 1e-4,
                    "train/grad_norm": 0.3,
                },
            )
    assert [p[1] for p in stage_panels([{"step": 1, "rollout/reward": 1.0}], "rl")][0] == "RL reward per iteration"
    _png_ok(training_curves(tmp_path / "stage3", tmp_path / "plots" / "s3.png"))
    _png_ok(training_curves(tmp_path / "rl", tmp_path / "plots" / "rl.png"))
    assert training_curves(tmp_path / "missing", tmp_path / "plots" / "x.png") is None


def test_bev_grid_and_bars(tmp_path):
    from coworld_rl.plots.bars import metric_bars
    from coworld_rl.plots.bev import _box, bev_grid, pick_scenes
    from coworld_rl.testing import synthetic_scenes

    # a box at (10, 2) heading +x is drawn with the driver's right (+y) downwards
    ring = _box(10.0, 2.0, 0.0, 4.0, 2.0)
    assert ring[:, 0].min() == pytest.approx(8.0) and ring[:, 1].max() == pytest.approx(-1.0)
    scenes = pick_scenes(synthetic_scenes(6), per_family=3)
    assert 0 < len(scenes) <= 6
    fut = np.stack([s.future for s in scenes])
    plans = {"w/o RL": fut * 0.9, "w/ RL": fut + [0, 0.5, 0]}
    samples = fut[:, None] + np.random.default_rng(0).normal(0, 0.5, (len(scenes), 4, 8, 3))
    _png_ok(bev_grid(scenes, tmp_path / "bev.png", plans, samples, {"w/ RL": np.ones(len(scenes))}, title="t"), 20000)
    rows = {"a": {"pdms": {"mean": 0.8, "lo": 0.7, "hi": 0.85}, "nc": 0.9}, "b": {"pdms": 0.7, "nc": 0.95}}
    _png_ok(metric_bars(rows, tmp_path / "bars.png"))


def test_plot_command_on_a_run_folder(tmp_path, capsys):
    from coworld_rl.plots.run import main

    run = tmp_path / "run"
    with MetricsLogger(run / "stage2") as log:
        log.log(1, loss=2.0, loss_traj=1.0)
        log.log(2, loss=1.0, loss_traj=0.5)
    keys = ["nc", "dac", "ddc", "ttc", "comfort", "ep", "pdms", "lk", "hc", "ec", "epdms"]
    for folder, v in (("log-replay", 0.95), ("stage2", 0.7)):
        (run / "eval" / folder).mkdir(parents=True)
        (run / "eval" / folder / "summary.json").write_text(json.dumps({"count": 3, "overall": {k: v for k in keys}}))
    assert main([str(run)]) == 0
    assert (run / "plots" / "curves_stage2.png").is_file() and (run / "plots" / "results.png").is_file()
    assert "no data folder" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="not a run folder"):
        main([str(tmp_path / "nope")])


def test_tensorboard_is_opt_in_from_the_command_line(tmp_path, monkeypatch):
    pytest.importorskip("tensorboard")
    import coworld_rl.cli as cli
    from coworld_rl.runlog import TENSORBOARD_ENV

    monkeypatch.delenv(TENSORBOARD_ENV, raising=False)
    with MetricsLogger(tmp_path / "off") as log:
        log.log(1, loss=1.0)
    assert not (tmp_path / "off" / "tensorboard").exists()
    seen = {}

    def fake_train(argv):  # stands in for a training command: it logs through MetricsLogger
        seen["argv"] = argv
        with MetricsLogger(tmp_path / "on") as log:
            log.log(1, loss=1.0, **{"rollout/reward": 0.5})
        return 0

    monkeypatch.setitem(cli.COMMANDS, "pretrain fake", ("test_plots:fake_train", ""))
    monkeypatch.setattr("test_plots.fake_train", fake_train, raising=False)
    assert cli.main(["pretrain", "fake", "--tensorboard", "--steps", "3"]) == 0
    assert seen["argv"] == ["--steps", "3"]
    events = list((tmp_path / "on" / "tensorboard").glob("events.out.tfevents.*"))
    assert events and events[0].stat().st_size > 0
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "on" / "tensorboard"))
    acc.Reload()
    assert {"loss", "rollout/reward"} <= set(acc.Tags()["scalars"])
