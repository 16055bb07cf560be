"""Checkpoints: one folder per run stage (DESIGN §3).

::

    CKPT/
      config.json          the resolved dataclass config of the run that wrote it
      model.safetensors    weights (normaliser buffers included)
      meta.json            stage, step, metrics, parent checkpoint path, library version
      trainer.pt           optional optimiser / scheduler / RNG state for resuming;
                           read with ``torch.load(weights_only=True)`` only

The folder is written as ``.CKPT.tmp-<pid>`` and renamed over the old one, so a killed run
always leaves the last complete checkpoint. Nothing is ever unpickled.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from coworld_rl import __version__


class CheckpointError(RuntimeError):
    """A checkpoint folder is missing, incomplete, of the wrong stage, or does not fit the model."""


def to_jsonable(obj: Any) -> Any:
    """Dataclasses (nested), paths and tuples -> JSON-ready values."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, float) and obj != obj:
        return None
    return obj


def save_checkpoint(
    path: Path | str,
    *,
    state_dict: dict[str, torch.Tensor],
    config: Any,
    stage: str,
    step: int,
    metrics: dict[str, float] | None = None,
    parent: str | Path | None = None,
    trainer_state: dict[str, Any] | None = None,
    extra_files: dict[str, bytes] | None = None,
) -> Path:
    """Write a checkpoint folder atomically and return its path.

    ``extra_files`` are copied verbatim into the folder (e.g. a tokenizer's JSON).
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    tensors = {k: v.detach().contiguous().cpu() for k, v in state_dict.items()}
    save_file(tensors, str(tmp / "model.safetensors"))
    (tmp / "config.json").write_text(json.dumps(to_jsonable(config), indent=2, sort_keys=True) + "\n")
    meta = {
        "stage": stage,
        "step": int(step),
        "metrics": to_jsonable(metrics or {}),
        "parent": str(parent) if parent is not None else None,
        "library_version": __version__,
    }
    (tmp / "meta.json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n")
    if trainer_state is not None:
        torch.save(trainer_state, tmp / "trainer.pt")
    for name, data in (extra_files or {}).items():
        (tmp / name).write_bytes(data)
    old = path.with_name(f".{path.name}.old-{os.getpid()}")
    if path.exists():
        os.replace(path, old)
    os.replace(tmp, path)
    if old.exists():
        shutil.rmtree(old)
    return path


@dataclasses.dataclass
class Checkpoint:
    """A loaded checkpoint: weights, the run's config as a dict, and meta."""

    path: Path
    state_dict: dict[str, torch.Tensor]
    config: dict[str, Any]
    meta: dict[str, Any]

    @property
    def stage(self) -> str:
        return self.meta["stage"]

    def trainer_state(self) -> dict[str, Any] | None:
        f = self.path / "trainer.pt"
        return torch.load(f, weights_only=True, map_location="cpu") if f.is_file() else None


def load_checkpoint(path: Path | str, stage: str | tuple[str, ...] | None = None) -> Checkpoint:
    """Load a checkpoint folder; ``stage`` checks that it was written by the expected stage.

    Raises :class:`CheckpointError` with the folder and the missing or bad file named.
    """
    path = Path(path)
    if not path.is_dir():
        raise CheckpointError(f"{path}: checkpoint folder does not exist")
    for name in ("config.json", "model.safetensors", "meta.json"):
        if not (path / name).is_file():
            raise CheckpointError(f"{path}: checkpoint is incomplete, {name} is missing")
    try:
        config = json.loads((path / "config.json").read_text())
        meta = json.loads((path / "meta.json").read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: config.json or meta.json is not valid JSON: {e}") from e
    try:
        state = load_file(str(path / "model.safetensors"))
    except Exception as e:  # safetensors raises its own error types
        raise CheckpointError(f"{path / 'model.safetensors'}: unreadable weights: {e}") from e
    if stage is not None:
        wanted = (stage,) if isinstance(stage, str) else stage
        if meta.get("stage") not in wanted:
            raise CheckpointError(f"{path}: meta.json says stage {meta.get('stage')!r}, expected one of {wanted}")
    return Checkpoint(path, state, config, meta)


def find_checkpoint(path: Path | str) -> Path:
    """Accept a checkpoint folder or a run-stage folder holding ``checkpoint/``."""
    path = Path(path)
    if (path / "meta.json").is_file():
        return path
    if (path / "checkpoint" / "meta.json").is_file():
        return path / "checkpoint"
    raise CheckpointError(f"{path}: neither a checkpoint folder nor a run folder with checkpoint/ inside")
