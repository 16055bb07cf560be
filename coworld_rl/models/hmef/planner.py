"""The Stage 3 planner :class:`HMEFPlanner` (frozen Stage 2 VLM + frozen teachers + the :class:`HMEF`
head) and loading it from a stage3 checkpoint (the registry's ``load_planner``)."""

from __future__ import annotations

import json
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from torch import nn

from coworld_rl.checkpoint import (
    CheckpointError,
    find_checkpoint,
    load_checkpoint,
    locate_recorded,
    recorded_parent_shas,
)
from coworld_rl.models.hmef.config import HMEFConfig, InputDims
from coworld_rl.models.hmef.features import (
    HMEFFeatures,
    _memo_for,
    _remember,
    compute_features,
    concat_features,
    scene_key,
)
from coworld_rl.models.hmef.layers import ActionNormalizer
from coworld_rl.models.hmef.model import HMEF, Condition, StepOutput, scene_noise
from coworld_rl.models.teachers import Teachers
from coworld_rl.models.vlm import ExpertVLM


class HMEFPlanner(nn.Module):
    """Frozen Stage 2 VLM + frozen teachers + the trainable :class:`HMEF` head: the Stage 3 planner.

    ``plan(batch) -> (B, T, 3)`` is deterministic (per-scene noise seeded by ``seed`` and the scene
    id); ``batch`` is a collated batch of :class:`~coworld_rl.types.Observation` s (``eval`` and the
    envs hand it nothing else; a Scene batch works too, only its t0 fields are read). The RL side
    uses :meth:`encode_condition`, :meth:`denoise_step` and :meth:`sample`.
    ``vlm`` / ``teachers`` may be ``None`` when only cached features are used. ``parents``: the
    ``{"stage2", "teachers"}`` checkpoints they were loaded from (:func:`load_planner` sets it).
    """

    def __init__(self, hmef: HMEF, vlm: Any = None, teachers: Any = None, seed: int = 0, steps: int | None = None):
        super().__init__()
        self.hmef, self.vlm, self.teachers = hmef, vlm, teachers
        self.seed, self.steps = int(seed), steps or hmef.cfg.steps
        self.parents: dict[str, Path] = {}
        for m in (vlm, teachers):
            if isinstance(m, nn.Module):
                m.eval().requires_grad_(False)

    @property
    def normalizer(self) -> ActionNormalizer:
        return self.hmef.normalizer

    @property
    def experts(self) -> tuple[str, ...]:
        return self.hmef.experts

    @property
    def device(self) -> torch.device:
        return self.hmef.fusion_logits.device

    @torch.no_grad()
    def features(self, batch) -> HMEFFeatures:
        """SceneBatch -> :class:`HMEFFeatures` (on the model's device) with the frozen VLM and teachers
        (read from the in-process memo when these frozen weights already saw these scenes)."""
        ids = [scene_key(s) for s in batch.scenes] if getattr(batch, "scenes", None) is not None else None
        memo = _memo_for(self.vlm, self.teachers) if ids else None
        if memo is not None and all(i in memo for i in ids):
            return concat_features([memo[i] for i in ids]).to(self.device)
        if hasattr(batch, "to"):
            batch = batch.to(self.device)
        feats = compute_features(self.vlm, self.teachers, batch)
        if memo is not None:
            _remember(memo, ids, feats)
        return feats

    def encode_condition(self, batch_or_feats) -> Condition:
        """Condition for a SceneBatch (frozen features computed here) or for :class:`HMEFFeatures`."""
        feats = batch_or_feats if isinstance(batch_or_feats, HMEFFeatures) else self.features(batch_or_feats)
        return self.hmef.encode_condition(feats)

    def denoise_step(self, x: torch.Tensor, tau, cond: Condition) -> StepOutput:
        return self.hmef.denoise_step(x, tau, cond)

    @torch.no_grad()
    def sample(
        self,
        batch,
        steps: int | None = None,
        generator: torch.Generator | None = None,
        return_chain: bool = True,
        noise: torch.Tensor | None = None,
    ):
        """ODE sample: ``traj (B, T, 3)`` (metres) and ``chain (B, K+1, T, 3)`` normalised, or None.

        Noise comes from ``noise`` if given, else ``generator``, else the per-scene seeded noise.
        """
        cond = self.encode_condition(batch)
        b = cond.batch_size
        if noise is None:
            shape = (b, *self.hmef.noise_shape())
            if generator is not None:
                noise = torch.randn(shape, generator=generator).to(cond.ego.device)
            else:
                ids = [s.scene_id for s in batch.scenes] if hasattr(batch, "scenes") else [str(i) for i in range(b)]
                noise = scene_noise(ids, self.seed, shape[1:], cond.ego.device)
        return self.hmef.sample_from_condition(cond, noise, steps or self.steps, return_chain)

    @torch.no_grad()
    def plan(self, batch) -> torch.Tensor:
        """(B, T, 3) ego-frame plan, deterministic."""
        was = self.training
        self.eval()
        traj, _ = self.sample(batch, return_chain=False)
        self.train(was)
        return traj


def _dataclass_from_dict(cls, d: dict[str, Any]):
    known = {f.name for f in fields(cls)}
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known})


def load_hmef(path: Path | str, device: str = "cpu") -> tuple[HMEF, dict[str, Any]]:
    """HMEF head from a stage3 checkpoint folder; returns (model, the checkpoint's config dict)."""
    ckpt = load_checkpoint(find_checkpoint(path), stage="stage3")
    return _hmef_of(ckpt, device), ckpt.config


def _hmef_of(ckpt, device: str) -> HMEF:
    try:
        cfg = _dataclass_from_dict(HMEFConfig, ckpt.config["stage3"]["model"])
        dims = _dataclass_from_dict(InputDims, ckpt.config["inputs"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(
            f"{ckpt.path / 'config.json'}: not a stage3 config (field 'stage3.model' / 'inputs'): {e}"
        ) from e
    model = HMEF(cfg, dims)
    state = {k[len("hmef.") :] if k.startswith("hmef.") else k: v for k, v in ckpt.state_dict.items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{ckpt.path / 'model.safetensors'}: weights do not fit HMEF "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    if not bool(model.normalizer.fitted):
        raise CheckpointError(f"{ckpt.path}: the action normaliser was never fitted")
    return model.to(device).eval()


def frozen_parents(ckpt) -> dict[str, Path]:
    """The Stage 2 and teachers checkpoints a loaded Stage 3 checkpoint was trained on, found again
    when its run folder was moved or copied: first ``meta.json``'s parents of that stage (relative
    to the run, sha256-checked), then the absolute ``stage3.stage2`` / ``stage3.teachers`` of its
    config, then those paths below the run folder (``runs/NAME/stage2`` beside ``runs/NAME/stage3``);
    any of them only when its weights have the sha256 ``meta.json`` recorded (old metas: unchecked)."""

    def stage_of(p: Path) -> str | None:
        try:
            return json.loads((find_checkpoint(p) / "meta.json").read_text()).get("stage")
        except CheckpointError:
            return None

    parents = [Path(p) for p in (ckpt.meta.get("parent") or "").split(";") if p]
    run_root = ckpt.path.parent.parent  # runs/NAME for runs/NAME/stage3/checkpoint
    return {
        name: locate_recorded(
            ckpt.config["stage3"].get(name),
            f"stage3.{name}",
            ckpt.path / "config.json",
            run_root,
            prefer=[p for p in parents if p.exists() and stage_of(p) == name],
            sha256s=recorded_parent_shas(ckpt.meta) or None,  # fallbacks only to the recorded weights
        )
        for name in ("stage2", "teachers")
    }


def load_planner(path: Path | str, device: str = "cpu", steps: int | None = None, seed: int = 0) -> HMEFPlanner:
    """Registry entry for stage "stage3": HMEF head + the frozen Stage 2 VLM and teachers it was
    trained on (found by :func:`frozen_parents`, so a moved or copied run loads its own)."""
    ckpt = load_checkpoint(find_checkpoint(path), stage="stage3")
    model, frozen = _hmef_of(ckpt, device), frozen_parents(ckpt)
    vlm = ExpertVLM.from_checkpoint(frozen["stage2"], device=device)
    teachers = Teachers.from_checkpoint(frozen["teachers"], device=device)
    planner = HMEFPlanner(model, vlm, teachers, seed=seed, steps=steps).eval()
    planner.parents = frozen
    return planner
