"""What the HMEF policy reads from the closed-loop env: raw observation TensorDicts -> the
:class:`~coworld_rl.data.SceneBatch` fields of the frozen models, their features, and the collector's
chain actor. The env side (:mod:`coworld_rl.envs.training`) never imports these."""

from __future__ import annotations

import functools

import torch
from tensordict import TensorDict

from coworld_rl.data import SceneBatch
from coworld_rl.models.hmef import HMEFFeatures, concat_features
from coworld_rl.rl.policy import ChainActor, FlowSDEPolicy


def _command_index(cmd: torch.Tensor) -> torch.Tensor:
    """(B,) or (B, 1) int, or (B, 4) one-hot (torchrl's Discrete encoding) -> (B,) int64."""
    if cmd.ndim == 2 and cmd.shape[-1] > 1:
        return cmd.float().argmax(-1)
    return cmd.reshape(cmd.shape[0]).long()


def observation_batch(obs: TensorDict) -> SceneBatch:
    """A flat ``[B]`` TensorDict of env observations -> the SceneBatch fields HMEF's frozen models read.

    Reads ``frames`` / ``history_frames (B, H, 3, h, w)`` (or ``image (B, 3, h, w)``; channels-last is accepted)
    uint8, ``history (B, H, 3)``, ``velocity (B, 2)``, ``acceleration (B, 2)``, ``command``.
    """
    keys = set(obs.keys())
    if "frames" in keys or "history_frames" in keys:
        frames = obs["frames" if "frames" in keys else "history_frames"]
    elif "image" in keys:
        frames = obs["image"][:, None]
    else:
        raise KeyError(f"observation_batch: the observation has no 'history_frames' or 'image' (keys {sorted(keys)})")
    if frames.shape[-1] == 3 and frames.shape[-3] != 3:
        frames = frames.movedim(-1, -3)
    missing = [k for k in ("history", "velocity", "acceleration", "command") if k not in keys]
    if missing:
        raise KeyError(f"observation_batch: the observation lacks {missing} (keys {sorted(keys)})")
    tensors = {
        "history_frames": frames.to(torch.uint8),
        "history": obs["history"].float(),
        "velocity": obs["velocity"].float(),
        "acceleration": obs["acceleration"].float(),
        "command": _command_index(obs["command"]),
    }
    return SceneBatch(None, tensors)  # no records: HMEFPlanner.features keeps no memo for live observations


@torch.no_grad()
def observation_features(planner, obs: TensorDict, batch_size: int) -> HMEFFeatures:
    """Frozen features of a flat ``[N]`` observation TensorDict, in chunks (ctx padded by concat)."""
    parts = [
        planner.features(observation_batch(obs[i : i + batch_size])).to("cpu")
        for i in range(0, obs.batch_size[0], batch_size)
    ]
    return concat_features(parts)


def features_of_observations(planner, td: TensorDict) -> HMEFFeatures:
    """``features_fn`` of :class:`~coworld_rl.rl.policy.ChainActor`: flat ``[N]`` observation rows ->
    the frozen features (picklable through ``functools.partial``, for collector workers)."""
    return planner.features(observation_batch(td))


def chain_actor(policy: FlowSDEPolicy) -> ChainActor:
    """The collector's policy: h3's ChainActor, fed from raw observations through the frozen models.
    Writes ``action (*B, 8, 3)`` metres, ``chain (*B, K+1, 8, 3)`` and ``action_log_prob (*B, K)``;
    the noise comes from torch's global RNG (seeded per iteration, or by the collector in workers)."""
    return ChainActor(policy, features_fn=functools.partial(features_of_observations, policy.planner))
