"""Every ```python block of README.md runs as written.

The blocks that read ``data/tiny`` and ``runs/tiny`` (the main job's folders) run in a folder
that holds a tiny stand-in of both, made here: synthetic scenes (``coworld_rl.testing``) with
their metric cache and challenging lists, and a tiny Stage 2 checkpoint saved by the project's
own checkpoint code. Each block runs in a fresh namespace, so each stays copyable on its own.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import torch

from coworld_rl.testing import TINY_VLM as TINY

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCKS = re.findall(r"^```python\n(.*?)^```$", README.read_text(), flags=re.S | re.M)
MAX_LINES = 300

TINY_VLM = {**TINY, "use_dyn": False}  # the smallest VLM that builds, without the world model


@pytest.fixture(scope="module")
def main_job_folder(tmp_path_factory) -> Path:
    """A folder shaped like the main job's: ``data/tiny`` (train, val, test shards, the manifest's
    challenging lists) and ``runs/tiny/stage2`` (a planner checkpoint)."""
    from coworld_rl.checkpoint import save_checkpoint
    from coworld_rl.data import collate, write_manifest, write_shard
    from coworld_rl.models.vlm import VLMConfig, batch_prompts, build_vlm
    from coworld_rl.rewards import metric_cache
    from coworld_rl.testing import synthetic_scenes

    root = tmp_path_factory.mktemp("main_job")
    data = root / "data" / "tiny"
    shards, ids = [], {}
    for i, split in enumerate(("train", "val", "test")):
        scenes = metric_cache([s.replace(split=split) for s in synthetic_scenes(6, seed=i, image_size=32)])
        name = f"{split}-00000.npz"
        shards.append({"file": name, "split": split, "count": len(scenes), "sha256": write_shard(data / name, scenes)})
        ids[split] = [s.scene_id for s in scenes]
    write_manifest(data, {"shards": shards, "challenging": {"scene_ids": ids}})

    torch.manual_seed(0)
    scenes = synthetic_scenes(4, image_size=32)
    vlm = build_vlm(VLMConfig(**TINY_VLM), batch_prompts(collate(scenes)))
    vlm.add_projections(d_jepa=8, d_geo=8, cond_dim=None)
    vlm.set_traj_stats(torch.stack([torch.from_numpy(s.future) for s in scenes]))
    save_checkpoint(
        root / "runs" / "tiny" / "stage2" / "checkpoint",
        state_dict={f"vlm.{k}": v for k, v in vlm.state_dict().items()},
        config={},
        stage="stage2",
        step=1,
        extra_files=vlm.extra_files(),
    )
    return root


def test_readme_is_a_short_users_document():
    assert len(README.read_text().splitlines()) <= MAX_LINES
    # the four API examples the README promises (planner, env, own planner, scorer) and a job from Python
    assert len(BLOCKS) >= 5


@pytest.mark.parametrize("index", range(len(BLOCKS)), ids=[f"block{i}" for i in range(len(BLOCKS))])
def test_readme_python_block_runs(index, main_job_folder, monkeypatch, capsys):
    monkeypatch.chdir(main_job_folder)
    code = compile(BLOCKS[index], f"README.md python block {index}", "exec")
    exec(code, {"__name__": "__main__"})  # an exception in the block fails the test
    assert capsys.readouterr().out.strip(), "every README block prints what it shows"
