"""The Ray paths, on a local Ray instance: ``collect --backend ray`` makes the same shards as the
local pool, and ``sweep --ray-address local`` runs its trials as Ray Tune trials with the same table
as the in-process sweep. Ray is in the dev extras; without it these tests skip."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")
pytest.importorskip("ray.tune")
HERE = Path(__file__).parent
sys.path.insert(0, str(HERE))


def test_ray_backend_makes_the_pool_shards(tmp_path):
    from test_faults import _collect_cfg

    from coworld_rl.envs.collect import collect

    pool = collect(_collect_cfg(tmp_path / "pool", workers=2, scenes=8))
    on_ray = collect(_collect_cfg(tmp_path / "ray", workers=2, scenes=8, backend="ray"))
    assert on_ray["complete"] and [s["sha256"] for s in on_ray["shards"]] == [s["sha256"] for s in pool["shards"]]
    assert not ray.is_initialized()  # collect shut down the instance it started


def run_one_on_fakes(spec: dict) -> list[dict]:
    """A Ray worker's trial: the real ``sweep.run_one`` with the fake frozen models the test's Stage 3
    was trained on (a worker is a fresh process, so the driver's monkeypatch does not reach it)."""
    from test_stage3 import use_fake_frozen_models

    from coworld_rl.workflows import sweep

    mp = pytest.MonkeyPatch()
    try:
        use_fake_frozen_models(mp)
        rows = sweep.run_one(spec)
    finally:
        mp.undo()
    Path(spec["folder"], "ran-on-ray.json").write_text(json.dumps({"pid": os.getpid()}))
    return rows


def test_sweep_on_ray_tune_equals_the_in_process_sweep(tmp_path, monkeypatch):
    from test_stage3 import train_fake_stage3

    from coworld_rl.rewards import metric_cache
    from coworld_rl.rl.policy import SDEConfig
    from coworld_rl.rl.train import RLConfig
    from coworld_rl.testing import synthetic_scenes
    from coworld_rl.workflows import sweep

    train = metric_cache(synthetic_scenes(16, seed=1))
    test = metric_cache([s.replace(split="test") for s in synthetic_scenes(6, seed=2)])
    data = train_fake_stage3(tmp_path, monkeypatch, train, test, steps=4)
    rl = RLConfig(
        subset="all",
        iterations=1,
        scenes_per_iter=8,
        group_size=4,
        minibatch_scenes=4,
        ckpt_every=1,
        sde=SDEConfig(steps=4),
        feature_batch=8,
    )

    def cfg(out: str, **kw) -> sweep.SweepConfig:
        return sweep.SweepConfig(
            rewards="pdms,collision-only",
            seeds=1,
            start=tmp_path / "runs" / "stage3",
            data=data,
            out=tmp_path / out,
            rl=rl,
            bootstrap=200,
            **kw,
        )

    local = sweep.run(cfg("local"))
    spec_of = sweep.trial_spec
    monkeypatch.setattr(
        sweep, "trial_spec", lambda *a, **k: {**spec_of(*a, **k), "runner": "test_ray:run_one_on_fakes"}
    )
    # Ray's workers inherit the environment of the raylet that ray.init starts: they find this module there
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")]))
    on_ray = sweep.run(cfg("ray", ray_address="local", ray_cpus_per_trial=1.0))

    trials = sorted((tmp_path / "ray" / "trials").glob("*-s0"))
    assert [t.name for t in trials] == ["collision-only-s0", "pdms-s0"]
    pids = {json.loads((t / "ran-on-ray.json").read_text())["pid"] for t in trials}
    assert os.getpid() not in pids  # the trials ran in Ray workers, not here
    assert (tmp_path / "ray" / "ray" / "sweep").is_dir()  # Tune's own experiment folder
    # the same trials: a worker's thread pool may round a score's sixth decimal the other way, no more
    for row in ("pdms", "collision-only"):
        for metric in ("pdms", "epdms", "nc", "ep"):
            a, b = on_ray["rows"][row][metric]["mean"], local["rows"][row][metric]["mean"]
            assert abs(a - b) <= 2e-6, (row, metric, a, b)
    assert not ray.is_initialized()
