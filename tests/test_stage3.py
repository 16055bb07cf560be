"""Stage 3 job end to end on a tiny synthetic data dir with fake frozen Stage 2 / teachers."""

from __future__ import annotations

import json
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from coworld_rl.checkpoint import save_checkpoint
from coworld_rl.data import collate, write_manifest, write_shard
from coworld_rl.models import hmef as H
from coworld_rl.testing import synthetic_scenes
from coworld_rl.trainer import OptimConfig

D_VLM, D_T = 16, 8


@dataclass
class FakeTokens:
    sem: torch.Tensor
    geo: torch.Tensor
    dyn: torch.Tensor
    traj: torch.Tensor
    ctx: torch.Tensor
    ctx_mask: torch.Tensor


class FakeVLM(torch.nn.Module):
    """Stand-in for Stage 2's ExpertVLM: tokens are a fixed random map of the ego state (geo group disabled)."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Linear(12 + 4, D_VLM)

    def expert_tokens(self, batch):
        x = torch.cat([batch.history.flatten(1) / 30, torch.nn.functional.one_hot(batch.command, 4).float()], -1)
        h = self.w(x)
        b = h.shape[0]
        n_ctx = 5 + b % 3  # ctx length varies between batches, as prompts do
        return FakeTokens(
            sem=h[:, None].repeat(1, 8, 1),
            geo=h.new_zeros(b, 0, D_VLM),
            dyn=h[:, None].repeat(1, 4, 1) * 0.5,
            traj=h[:, None].repeat(1, 8, 1),
            ctx=h[:, None].repeat(1, n_ctx, 1),
            ctx_mask=torch.ones(b, n_ctx, dtype=torch.bool),
        )

    @classmethod
    def from_checkpoint(cls, path, device="cpu"):
        torch.manual_seed(0)
        return cls()


class FakeTeachers(torch.nn.Module):
    def _tok(self, frames):
        x = frames.float().mean((2, 3, 4))  # (B, F)
        return x[..., None, None].expand(*x.shape, 4, D_T) / 255

    def jepa_tokens(self, frames):
        return self._tok(frames)

    def geo_tokens(self, frames):
        return self._tok(frames) * 2

    @classmethod
    def from_checkpoint(cls, path, device="cpu"):
        return cls()


def write_data_and_fake_parents(tmp_path: Path, train, test) -> Path:
    """A data dir of one train, one val (the test scenes relabelled) and one test shard, plus
    placeholder stage2 / teachers checkpoints."""
    data = tmp_path / "data"
    shards = []
    val = [s.replace(split="val") for s in test]
    for name, scenes in (("train-00000.npz", train), ("val-00000.npz", val), ("test-00000.npz", test)):
        sha = write_shard(data / name, scenes)
        shards.append({"file": name, "split": scenes[0].split, "count": len(scenes), "sha256": sha})
    write_manifest(data, {"shards": shards})
    for name in ("stage2", "teachers"):
        save_checkpoint(tmp_path / name / "checkpoint", state_dict={"x": torch.zeros(1)}, config={}, stage=name, step=1)
    return data


def train_fake_stage3(tmp_path: Path, monkeypatch, train, test, steps: int) -> Path:
    """A Stage 3 run (``tmp_path/runs/stage3``) trained ``steps`` steps on fake frozen models, which
    its loader then finds (the RL, sweep and closed-loop tests start from it); returns the data dir."""
    from coworld_rl.pretrain import stage3

    data = write_data_and_fake_parents(tmp_path, train, test)
    with pytest.warns(UserWarning):
        stage3.train(_cfg(tmp_path, data, steps), FakeVLM.from_checkpoint(None), FakeTeachers())
    use_fake_frozen_models(monkeypatch)
    return data


def use_fake_frozen_models(monkeypatch) -> None:
    """Make Stage 3's loader find FakeVLM / FakeTeachers where it imports the real ones."""
    # the real modules first (the patches are undone after the test; what imports them at module level keeps them)
    from coworld_rl.models.hmef import planner as hmef_planner
    from coworld_rl.pretrain import stage2, stage3  # noqa: F401

    fake_vlm = types.ModuleType("coworld_rl.models.vlm")
    fake_vlm.ExpertVLM = FakeVLM
    fake_t = types.ModuleType("coworld_rl.models.teachers")
    fake_t.Teachers = FakeTeachers
    monkeypatch.setitem(sys.modules, "coworld_rl.models.vlm", fake_vlm)
    monkeypatch.setitem(sys.modules, "coworld_rl.models.teachers", fake_t)
    for module in (hmef_planner, stage3):  # and where they were imported already, at module level
        monkeypatch.setattr(module, "ExpertVLM", FakeVLM)
        monkeypatch.setattr(module, "Teachers", FakeTeachers)


@pytest.fixture()
def setup(tmp_path: Path):
    train, test = synthetic_scenes(40, seed=1), [s.replace(split="test") for s in synthetic_scenes(8, seed=2)]
    return tmp_path, write_data_and_fake_parents(tmp_path, train, test), test


def _cfg(tmp_path, data, steps):
    from coworld_rl.pretrain.stage3 import Stage3Config

    model = H.HMEFConfig(d_model=32, n_heads=4, n_layers=1, expert_layers=1, n_latents=2, mlp_ratio=2.0)
    return Stage3Config(
        data=data,
        stage2=tmp_path / "stage2",
        teachers=tmp_path / "teachers",
        out=tmp_path / "runs",
        model=model,
        optim=OptimConfig(steps=steps, batch_size=16, lr=1e-3, warmup_steps=2, log_every=2, ckpt_every=4),
        threads=1,
        feature_batch=16,
    )


def test_stage3_trains_resumes_and_loads(setup, monkeypatch):
    from coworld_rl.pretrain import stage3

    tmp_path, data, test = setup
    with pytest.warns(UserWarning, match="challenging"):
        s1 = stage3.train(_cfg(tmp_path, data, 6), FakeVLM.from_checkpoint(None), FakeTeachers())
    run = tmp_path / "runs" / "stage3"
    assert s1["step"] == 6 and s1["inputs"]["experts"] == ["sem", "dyn", "traj"]
    assert (run / "checkpoint" / "model.safetensors").is_file() and (run / "features" / "train.safetensors").is_file()
    alpha = json.loads((run / "alpha.json").read_text())["alpha"]
    assert set(alpha) == {"sem", "dyn", "traj"} and abs(sum(alpha.values()) - 1) < 1e-5
    rows = [json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()]
    assert rows[-1]["step"] == 6 and "eval/ade" in rows[-1] and "alpha_dyn" in rows[0]
    # resume: a longer run continues from step 6 (and reuses the feature cache)
    with pytest.warns(UserWarning):
        s2 = stage3.train(_cfg(tmp_path, data, 10), FakeVLM.from_checkpoint(None), FakeTeachers())
    assert s2["step"] == 10
    assert [
        r["step"] for r in (json.loads(l) for l in (run / "metrics.jsonl").read_text().splitlines()) if "loss" in r
    ][:3] == [2, 4, 6]

    # load_planner through the registry, with the frozen models it names
    use_fake_frozen_models(monkeypatch)
    from coworld_rl.models.registry import planner_from_checkpoint

    planner = planner_from_checkpoint(run)
    batch = collate(test)
    p1, p2 = planner.plan(batch), planner.plan(collate(test[:3]))
    assert p1.shape == (8, 8, 3) and torch.isfinite(p1).all()
    torch.testing.assert_close(p1[:3], p2, rtol=1e-4, atol=1e-4)  # per-scene noise: batch-independent
    traj, chain = planner.sample(batch, steps=5, generator=torch.Generator().manual_seed(0))
    assert chain.shape == (8, 6, 8, 3)
    # the checkpoint's normaliser is the one fitted on the training split
    from coworld_rl.data import load_scenes

    ref = H.ActionNormalizer()
    ref.fit(torch.stack([torch.from_numpy(s.future) for s in load_scenes(data, "train")]), per_step=True)
    torch.testing.assert_close(planner.normalizer.lo, ref.lo)
    torch.testing.assert_close(planner.normalizer.hi, ref.hi)


def test_cli_parses_presets():
    from coworld_rl.config import cli
    from coworld_rl.pretrain.stage3 import full, tiny

    cfg = cli(
        {"tiny": tiny, "full": full},
        ["--preset", "tiny", "--data", "D", "--stage2", "S", "--out", "runs/x", "--model.steps", "5"],
    )
    assert cfg.model.steps == 5 and cfg.run_dir == Path("runs/x/stage3") and cfg.model.d_model == 64
