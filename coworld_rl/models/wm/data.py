"""Data helpers of the world-model jobs: scene loading with the subset fallback, frame tensors,
and a small synthetic data directory for end-to-end tries before real scenes exist."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from coworld_rl.data import load_scenes, write_manifest, write_shard
from coworld_rl.testing import synthetic_scenes
from coworld_rl.types import Scene


def load_split(data_dir: str | Path, split: str, subset: str = "auto", limit: int | None = None) -> list[Scene]:
    """Scenes of ``split`` (``subset`` as :func:`~coworld_rl.data.load_scenes`); a clear error when none are there."""
    scenes = load_scenes(data_dir, split, subset, limit=limit or None)
    if not scenes:
        raise ValueError(f"{data_dir}: no {split!r} scenes (subset {subset!r})")
    return scenes


def clip_frames(scenes: Sequence[Scene]) -> np.ndarray:
    """``(B, H + T, 3, h, w)`` uint8: history frames then future frames of each scene."""
    return np.stack([np.concatenate([s.history_frames, s.future_frames]) for s in scenes])


def write_synthetic_data(
    data_dir: str | Path,
    n_train: int = 480,
    n_test: int = 96,
    image_size: int = 64,
    shard_size: int = 128,
    seed: int = 0,
    n_val: int = 0,
) -> Path:
    """A data directory of :func:`coworld_rl.testing.synthetic_scenes` (straight roads, lane changes)."""
    data_dir = Path(data_dir)
    data_dir.mkdir(parents=True, exist_ok=True)
    shards = []
    for split, n, s in (("train", n_train, seed), ("val", n_val, seed + 4999), ("test", n_test, seed + 7919)):
        if n == 0:
            continue
        scenes = synthetic_scenes(n, seed=s, image_size=image_size, split=split)
        for k in range(0, n, shard_size):
            name = f"{split}-{k // shard_size:05d}.npz"
            part = scenes[k : k + shard_size]
            shards.append(
                {"file": name, "split": split, "count": len(part), "sha256": write_shard(data_dir / name, part)}
            )
    write_manifest(data_dir, {"shards": shards, "source": "coworld_rl.testing.synthetic_scenes"})
    return data_dir
