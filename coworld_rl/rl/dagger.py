"""DAgger's aggregated dataset for closed-loop RL (``PPOConfig.dagger_replay``; Ross et al., 2011).

Every state the policy visits gets the expert's plan (``PlanningEnv(expert_labels=True)``); the run
keeps all of them with their frozen HMEF features and, after each iteration's PPO epochs, takes
extra optimiser steps of the DAgger term on minibatches drawn from the whole set. Each iteration's
states are one safetensors file, so a resume rebuilds the set exactly. With
``PPOConfig.dagger_demos`` the set starts from DAgger's D₀, the expert's own demonstrations: Stage 3's
training scenes with their logged futures (:func:`demonstrations`), rebuilt from the data on a resume.

Shapes: a dataset is a TensorDict ``[M]`` of ``features`` (the HMEFFeatures tensors; the context
padded and masked to the longest) and :data:`LABEL_KEY` ``(M, 8, 3)`` (metres, ego frame of the state).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDict

from coworld_rl.checkpoint import CheckpointError, find_checkpoint
from coworld_rl.data import load_scenes
from coworld_rl.envs.training import LABEL_KEY  # noqa: F401  (re-exported: the label's name)
from coworld_rl.integrity import (
    IntegrityError,
    check_finite_params,
    nonfinite_step,
    nonfinite_tensors,
    read_checked_tensors,
    write_checked_tensors,
)
from coworld_rl.models.hmef import HMEFFeatures, compute_features_for, concat_features
from coworld_rl.pretrain.stage3 import stored_features
from coworld_rl.rl.value import ClosedLoopPPOLoss

REPLAY_DIR = "dagger_replay"
"""Folder of ``OUT/rl-closed`` that holds one safetensors file of labelled states per iteration."""


def aggregate(replay: TensorDict | None, td: TensorDict) -> TensorDict:
    """DAgger's dataset ``[M]`` (``features``, :data:`LABEL_KEY`) with the labelled states of ``td``
    appended (its unlabelled, all-NaN rows left out); the variable-length context is padded (masked) to the
    longest, as in one batch."""
    labelled = torch.isfinite(td[LABEL_KEY]).flatten(1).all(1)
    if not labelled.all():
        td = td[labelled]
    if replay is None:
        return td.select("features", LABEL_KEY).clone()
    feats = concat_features([HMEFFeatures.from_tensors(dict(x["features"].items())) for x in (replay, td)])
    n = replay.batch_size[0] + td.batch_size[0]
    return TensorDict(
        {
            "features": TensorDict(feats.tensors(), batch_size=[n]),
            LABEL_KEY: torch.cat([replay[LABEL_KEY], td[LABEL_KEY]]),
        },
        batch_size=[n],
    )


def demonstrations(
    stage3: Path, n: int, planner, data: Path | None, feature_batch: int, device: str, seed: int
) -> TensorDict:
    """DAgger's D₀ ``[n]``: ``n`` (-1: all) of the Stage 3 run's training scenes (its data and subset,
    or the scenes of ``data``; drawn by ``seed`` without replacement), their frozen features (Stage 3's feature
    cache when it holds exactly those scenes, else computed) and their logged futures as labels."""
    run_cfg = find_checkpoint(stage3).parent / "config.json"
    cfg = json.loads(run_cfg.read_text()).get("stage3", {}) if run_cfg.is_file() else {}  # {"inputs", "stage3"}
    if data is None and "data" not in cfg:
        raise ValueError(f"ppo.dagger_demos: {run_cfg} names no data folder (start from a Stage 3 run, or pass --data)")
    scenes = load_scenes(
        Path(data or cfg["data"]), "train", cfg.get("subset", "auto"), limit=cfg.get("limit_train") or None
    )
    n = len(scenes) if n == -1 else n
    if len(scenes) < n:
        raise ValueError(f"ppo.dagger_demos = {n}: the training split holds only {len(scenes)} scenes")
    feats = stored_features(stage3, scenes, **planner.parents) if planner.parents else None
    if feats is None:
        feats = compute_features_for(scenes, planner.vlm, planner.teachers, feature_batch, device, "dagger demos")
    idx = torch.randperm(len(scenes), generator=torch.Generator().manual_seed(seed))[:n].sort().values
    future = torch.stack([torch.from_numpy(scenes[i].future) for i in idx.tolist()]).float()
    return TensorDict(
        {"features": TensorDict(feats.index(idx).tensors(), batch_size=[n]), LABEL_KEY: future}, batch_size=[n]
    )


def save_replay_part(run_dir: Path, it: int, td: TensorDict) -> None:
    """Iteration ``it``'s labelled states (``features``, :data:`LABEL_KEY` of ``td``) -> ``REPLAY_DIR/it.safetensors``
    (atomic; a few MB, where the whole dataset in every checkpoint grew to ~160 MB a write)."""
    flat = td.select("features", LABEL_KEY).flatten_keys(".")
    tensors = dict(flat.items())
    bad = nonfinite_tensors(tensors)
    if bad:
        raise CheckpointError(f"{run_dir / REPLAY_DIR}: iteration {it}'s states hold NaN/inf in {bad[:3]}; not stored")
    write_checked_tensors(run_dir / REPLAY_DIR / f"{it:05d}.safetensors", tensors, {"iteration": str(it)})


def load_replay(run_dir: Path, iterations: int) -> TensorDict | None:
    """DAgger's dataset after ``iterations`` iterations, rebuilt from its per-iteration files in order
    (the same :func:`aggregate` calls as the run made, so the same tensors)."""
    replay = None
    for it in range(1, iterations + 1):
        path = run_dir / REPLAY_DIR / f"{it:05d}.safetensors"
        try:  # sha256 of the contents, stored with them: a flipped bit is refused, never trained on
            tensors = read_checked_tensors(path, {"iteration": str(it)})
        except IntegrityError as e:
            raise CheckpointError(
                f"{e}; the DAgger dataset of this run cannot be rebuilt "
                f"for a resume at iteration {iterations} (start the run again in a new --out)"
            ) from None
        replay = aggregate(replay, TensorDict(tensors, batch_size=[len(tensors[LABEL_KEY])]).unflatten_keys("."))
    return replay


def replay_update(
    loss_module: ClosedLoopPPOLoss,
    optim: torch.optim.Optimizer,
    replay: TensorDict,
    steps: int,
    minibatch: int,
    grad_clip: float,
    generator: torch.Generator,
) -> dict[str, float]:
    """``steps`` minibatches of ``minibatch`` states drawn (with replacement) from ``replay`` ``[M]``
    (``features``, :data:`LABEL_KEY`: every state labelled so far), each one optimiser step on
    ``loss_dagger`` alone; returns their mean ``replay/*`` and ``replay/states``."""
    actor_params = [p for p in loss_module.chain_loss.policy.actor.parameters() if p.requires_grad]
    sums: dict[str, float] = {}
    for _ in range(steps):
        idx = torch.randint(replay.batch_size[0], (minibatch,), generator=generator)
        out = loss_module.dagger_terms(replay[idx])
        optim.zero_grad(set_to_none=True)  # the critic gets no gradient, so AdamW leaves it as it is
        out["loss_dagger"].backward()
        gn = torch.nn.utils.clip_grad_norm_(actor_params, grad_clip)
        if not nonfinite_step(out["loss_dagger"], gn, optim):
            optim.step()
        else:
            sums["skipped_nonfinite"] = sums.get("skipped_nonfinite", 0.0) + 1.0
            continue
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) / steps
    logs = {f"replay/{k}": v for k, v in sums.items()}
    check_finite_params(loss_module.chain_loss.policy.actor, "DAgger replay update")
    logs["replay/states"] = float(replay.batch_size[0])
    return logs
