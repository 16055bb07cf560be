"""DAgger's aggregated dataset for closed-loop RL (``PPOConfig.dagger_replay``; Ross et al., 2011).

Every state the policy visits gets the expert's plan (``PlanningEnv(expert_labels=True)``); the run
keeps all of them with their frozen HMEF features and, after each iteration's PPO epochs, takes
extra optimiser steps of the DAgger term on minibatches drawn from the whole set. Each iteration's
states are one safetensors file, so a resume rebuilds the set exactly.

Shapes: a dataset is a TensorDict ``[M]`` of ``features`` (the HMEFFeatures tensors; the context
padded and masked to the longest) and :data:`LABEL_KEY` ``(M, 8, 3)`` (metres, ego frame of the state).
"""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from coworld_rl.checkpoint import CheckpointError
from coworld_rl.data import read_tensor_cache, write_tensor_cache
from coworld_rl.models.hmef import HMEFFeatures, concat_features
from coworld_rl.rl.value import ClosedLoopPPOLoss

LABEL_KEY = "expert_plan"
"""The DAgger label (``info["expert_plan"]``, (8, 3) ego frame of the returned observation), kept only
when labels are asked for (``PPOConfig.dagger_coef > 0``)."""
REPLAY_DIR = "dagger_replay"
"""Folder of ``OUT/rl-closed`` that holds one safetensors file of labelled states per iteration."""


def aggregate(replay: TensorDict | None, td: TensorDict) -> TensorDict:
    """DAgger's dataset ``[M]`` (``features``, :data:`LABEL_KEY`) with the labelled states of ``td``
    appended; the variable-length context is padded (masked) to the longest, as in one batch."""
    if replay is None:
        return td.select("features", LABEL_KEY).clone()
    feats = concat_features([HMEFFeatures.from_tensors(dict(x["features"].items())) for x in (replay, td)])
    n = replay.batch_size[0] + td.batch_size[0]
    return TensorDict({"features": TensorDict(feats.tensors(), batch_size=[n]),
                       LABEL_KEY: torch.cat([replay[LABEL_KEY], td[LABEL_KEY]])}, batch_size=[n])


def save_replay_part(run_dir: Path, it: int, td: TensorDict) -> None:
    """Iteration ``it``'s labelled states (``features``, :data:`LABEL_KEY` of ``td``) -> ``REPLAY_DIR/it.safetensors``
    (atomic; a few MB, where the whole dataset in every checkpoint grew to ~160 MB a write)."""
    flat = td.select("features", LABEL_KEY).flatten_keys(".")
    write_tensor_cache(run_dir / REPLAY_DIR / f"{it:05d}.safetensors", dict(flat.items()), {"iteration": str(it)})


def load_replay(run_dir: Path, iterations: int) -> TensorDict | None:
    """DAgger's dataset after ``iterations`` iterations, rebuilt from its per-iteration files in order
    (the same :func:`aggregate` calls as the run made, so the same tensors)."""
    replay = None
    for it in range(1, iterations + 1):
        path = run_dir / REPLAY_DIR / f"{it:05d}.safetensors"
        hit = read_tensor_cache(path, {"iteration": str(it)})
        if hit is None:
            raise CheckpointError(f"{path}: missing or unreadable; the DAgger dataset of this run cannot be rebuilt "
                                  f"for a resume at iteration {iterations} (start the run again in a new --out)")
        replay = aggregate(replay, TensorDict(hit[0], batch_size=[len(hit[0][LABEL_KEY])]).unflatten_keys("."))
    return replay


def replay_update(loss_module: ClosedLoopPPOLoss, optim: torch.optim.Optimizer, replay: TensorDict, steps: int,
                  minibatch: int, grad_clip: float, generator: torch.Generator) -> dict[str, float]:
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
        torch.nn.utils.clip_grad_norm_(actor_params, grad_clip)
        optim.step()
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v.detach()) / steps
    logs = {f"replay/{k}": v for k, v in sums.items()}
    logs["replay/states"] = float(replay.batch_size[0])
    return logs
