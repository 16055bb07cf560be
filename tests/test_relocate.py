"""Relocatable runs: a Stage 3 / RL run tree copied elsewhere (the original deleted) loads its own
frozen Stage 2, teachers and Stage 3 parents; a missing one fails with one line naming the field."""

from __future__ import annotations

import json
import shutil
import sys
import types
from pathlib import Path

import pytest
import torch
from test_stage3 import FakeTeachers, FakeVLM, write_data_and_fake_parents

from coworld_rl.checkpoint import CheckpointError, save_checkpoint
from coworld_rl.testing import synthetic_scenes


def _recording_fakes(monkeypatch) -> dict[str, Path]:
    """Fake frozen models whose loaders record the checkpoint path they were handed."""
    seen: dict[str, Path] = {}

    class VLM(FakeVLM):
        @classmethod
        def from_checkpoint(cls, path, device="cpu"):
            seen["stage2"] = Path(path)
            return FakeVLM.from_checkpoint(path, device)

    class Teachers(FakeTeachers):
        @classmethod
        def from_checkpoint(cls, path, device="cpu"):
            seen["teachers"] = Path(path)
            return FakeTeachers()

    # the real modules first (the patches are undone after the test; what imports them at module level keeps them)
    from coworld_rl.models.hmef import planner as hmef_planner
    from coworld_rl.pretrain import stage2, stage3  # noqa: F401

    for name, attr, cls in (("vlm", "ExpertVLM", VLM), ("teachers", "Teachers", Teachers)):
        mod = types.ModuleType(f"coworld_rl.models.{name}")
        setattr(mod, attr, cls)
        monkeypatch.setitem(sys.modules, f"coworld_rl.models.{name}", mod)
        for module in (hmef_planner, stage3):  # where they are imported at module level
            monkeypatch.setattr(module, attr, cls)
    return seen


@pytest.fixture()
def moved_run(tmp_path):
    """A tiny trained run tree runs/A (data, stage2, teachers, stage3, rl) copied to runs/B, A deleted."""
    from coworld_rl.models import hmef as H
    from coworld_rl.pretrain import stage3
    from coworld_rl.pretrain.stage3 import Stage3Config
    from coworld_rl.trainer import OptimConfig

    a = tmp_path / "runs" / "A"
    train, test = synthetic_scenes(24, seed=1), [s.replace(split="test") for s in synthetic_scenes(4, seed=2)]
    data = write_data_and_fake_parents(a, train, test)
    cfg = Stage3Config(
        data=data,
        stage2=a / "stage2",
        teachers=a / "teachers",
        out=a,
        threads=1,
        feature_batch=16,
        model=H.HMEFConfig(d_model=32, n_heads=4, n_layers=1, expert_layers=1, n_latents=2, mlp_ratio=2.0),
        optim=OptimConfig(steps=2, batch_size=8, lr=1e-3, warmup_steps=1, log_every=1, ckpt_every=2),
    )
    with pytest.warns(UserWarning):
        stage3.train(cfg, FakeVLM.from_checkpoint(None), FakeTeachers())
    s3 = a / "stage3" / "checkpoint"
    hmef, _ = H.load_hmef(s3)
    actor = {f"actor.{k}": v + 1.0 if v.is_floating_point() else v for k, v in hmef.state_dict().items()}
    save_checkpoint(a / "rl" / "checkpoint", state_dict=actor, config={}, stage="rl", step=1, parent=s3)
    b = tmp_path / "runs" / "B"
    shutil.copytree(a, b)
    shutil.rmtree(a)
    return a, b


def test_copied_stage3_run_loads_its_own_frozen_parents(moved_run, monkeypatch):
    from coworld_rl.models.registry import planner_from_checkpoint

    a, b = moved_run
    seen = _recording_fakes(monkeypatch)
    planner = planner_from_checkpoint(b / "stage3")
    assert seen == {
        "stage2": (b / "stage2" / "checkpoint").resolve(),
        "teachers": (b / "teachers" / "checkpoint").resolve(),
    }
    cfg = json.loads((b / "stage3" / "checkpoint" / "config.json").read_text())["stage3"]
    assert cfg["stage2"] == str((a / "stage2").resolve())  # the config still records the deleted original
    assert planner.hmef.normalizer.fitted

    # an old checkpoint (absolute parent in meta.json, no checksums): the config's recorded paths,
    # looked up below the run folder
    meta_file = b / "stage3" / "checkpoint" / "meta.json"
    meta = json.loads(meta_file.read_text())
    meta.pop("parents")
    meta["parent"] = str((a / "stage2" / "checkpoint").resolve())
    meta_file.write_text(json.dumps(meta))
    seen.clear()
    planner_from_checkpoint(b / "stage3")
    assert seen == {"stage2": (b / "stage2").resolve(), "teachers": (b / "teachers").resolve()}

    shutil.rmtree(b / "teachers")
    with pytest.raises(
        CheckpointError,
        match=r"config.json: field 'stage3.teachers' is .*A/teachers'; none of these "
        r"exists: .*A/teachers, .*B/teachers, .*B/A/teachers",
    ):
        planner_from_checkpoint(b / "stage3")


def test_copied_rl_run_loads_its_own_stage3(moved_run, monkeypatch):
    from coworld_rl.rl.policy import load_planner

    a, b = moved_run
    _recording_fakes(monkeypatch)
    planner = load_planner(b / "rl")
    from coworld_rl.models.hmef import load_hmef

    base, _ = load_hmef(b / "stage3")
    k = next(k for k, v in base.state_dict().items() if v.is_floating_point())
    torch.testing.assert_close(
        planner.hmef.state_dict()[k], base.state_dict()[k] + 1.0
    )  # the RL weights, on B's Stage 3

    meta_file = b / "rl" / "checkpoint" / "meta.json"  # an old meta: the absolute path of the deleted original
    meta = json.loads(meta_file.read_text())
    meta.pop("parents")
    meta["parent"] = str((a / "stage3" / "checkpoint").resolve())
    meta_file.write_text(json.dumps(meta))
    assert load_planner(b / "rl").hmef.normalizer.fitted
    shutil.rmtree(b / "stage3")
    with pytest.raises(
        CheckpointError,
        match=r"rl/checkpoint/meta.json: field 'parent' is .*A/stage3/checkpoint'; "
        r"none of these exists: .*B/checkpoint, .*B/stage3/checkpoint",
    ):
        load_planner(b / "rl")
