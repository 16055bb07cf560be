"""Planners from checkpoints: ``meta.json``'s stage picks the loader (imported lazily).

Each loader is ``load_planner(path: Path, device: str) -> Planner``, where a Planner has
``plan(batch) -> Tensor (B, T, 3)`` in the ego frame, deterministic at eval. ``batch`` is a
collated batch of :class:`~coworld_rl.types.Observation` s (``coworld_rl.data.collate``): the
planner input contract, what ``eval`` and the envs hand every learned planner. None of these
planners is privileged (``privileged`` is absent, i.e. False).
"""

from __future__ import annotations

import importlib
from pathlib import Path

from coworld_rl.checkpoint import CheckpointError, find_checkpoint

PLANNER_LOADERS: dict[str, str] = {
    "stage2": "coworld_rl.models.vlm:load_planner",
    "stage3": "coworld_rl.models.hmef:load_planner",
    "rl": "coworld_rl.rl.policy:load_planner",
    "sb3": "coworld_rl.baselines.sb3:load_planner",
    "rl-closed": "coworld_rl.rl.ppo:load_planner",
}


def planner_from_checkpoint(path: Path | str, device: str = "cpu"):
    """Load the planner stored in a checkpoint (or run) folder."""
    import json

    ckpt = find_checkpoint(path)
    stage = json.loads((ckpt / "meta.json").read_text()).get("stage")
    if stage not in PLANNER_LOADERS:
        raise CheckpointError(f"{ckpt}: stage {stage!r} holds no planner; planners come from {sorted(PLANNER_LOADERS)}")
    module, func = PLANNER_LOADERS[stage].split(":")
    return getattr(importlib.import_module(module), func)(ckpt, device)
