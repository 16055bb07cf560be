"""What HMEF reads about a batch of scenes: :class:`HMEFFeatures` (frozen Stage 2 expert tokens,
current-frame teacher tokens, ego state), computed with the frozen models, concatenated, and
memoised per process by the frozen weights' checksum."""

from __future__ import annotations

import zlib
from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from coworld_rl.data import iterate_batches
from coworld_rl.models.hmef.config import EXPERTS, InputDims
from coworld_rl.sealed import public_id
from coworld_rl.types import observe


@dataclass
class HMEFFeatures:
    """Everything HMEF reads about a batch of scenes (frozen features + ego state). Shapes:

    ``sem/geo/dyn/traj (B, n_e, d_vlm)`` expert tokens (n_e = 0: group disabled);
    ``ctx (B, L_ctx, d_vlm)``, ``ctx_mask (B, L_ctx) bool`` (True = real token);
    ``jepa (B, n_j, d_jepa)``, ``geo_scene (B, n_g, d_geo)`` current-frame teacher tokens;
    ``history (B, H, 3)``, ``velocity (B, 2)``, ``acceleration (B, 2)``, ``command (B,) int64``.
    """

    sem: torch.Tensor
    geo: torch.Tensor
    dyn: torch.Tensor
    traj: torch.Tensor
    ctx: torch.Tensor
    ctx_mask: torch.Tensor
    jepa: torch.Tensor
    geo_scene: torch.Tensor
    history: torch.Tensor
    velocity: torch.Tensor
    acceleration: torch.Tensor
    command: torch.Tensor

    def tensors(self) -> dict[str, torch.Tensor]:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> HMEFFeatures:
        missing = [f.name for f in fields(cls) if f.name not in t]
        if missing:
            raise KeyError(f"HMEFFeatures: missing tensors {missing}")
        return cls(**{f.name: t[f.name] for f in fields(cls)})

    def index(self, idx) -> HMEFFeatures:
        return HMEFFeatures(**{k: v[idx] for k, v in self.tensors().items()})

    def to(self, device) -> HMEFFeatures:
        return HMEFFeatures(**{k: v.to(device) for k, v in self.tensors().items()})

    @property
    def batch_size(self) -> int:
        return int(self.history.shape[0])


def ego_from_batch(batch) -> dict[str, torch.Tensor]:
    """The ego fields of a :class:`~coworld_rl.data.SceneBatch` that HMEF reads."""
    return {
        "history": batch.history.float(),
        "velocity": batch.velocity.float(),
        "acceleration": batch.acceleration.float(),
        "command": batch.command.long(),
    }


@torch.no_grad()
def compute_features(vlm, teachers, batch) -> HMEFFeatures:
    """Frozen Stage 2 expert tokens and current-frame teacher tokens for a SceneBatch.

    ``vlm.expert_tokens(batch)`` gives sem/geo/dyn/traj/ctx/ctx_mask; the teachers read the current
    frame ``history_frames[:, -1:]`` (B, 1, 3, h, w) uint8 and return (B, 1, n, d).
    """
    if vlm is None or teachers is None:
        raise RuntimeError(
            "HMEFPlanner: the frozen Stage 2 VLM and teachers are needed to compute features from scenes"
        )
    tok = vlm.expert_tokens(batch)
    cur = batch.history_frames[:, -1:]
    jepa, geo = teachers.jepa_tokens(cur)[:, -1], teachers.geo_tokens(cur)[:, -1]
    return HMEFFeatures(
        sem=tok.sem,
        geo=tok.geo,
        dyn=tok.dyn,
        traj=tok.traj,
        ctx=tok.ctx,
        ctx_mask=tok.ctx_mask.bool(),
        jepa=jepa,
        geo_scene=geo,
        **{k: v.to(tok.ctx.device) for k, v in ego_from_batch(batch).items()},
    )


def _pad_to(t: torch.Tensor, n: int) -> torch.Tensor:
    return F.pad(t, (0, 0, 0, n - t.shape[1])) if t.ndim == 3 else F.pad(t, (0, n - t.shape[1]))


def concat_features(parts: Sequence[HMEFFeatures]) -> HMEFFeatures:
    """Concatenate feature batches along B, padding the variable-length ctx (and its mask)."""
    n_ctx = max(p.ctx.shape[1] for p in parts)
    out: dict[str, torch.Tensor] = {}
    for name in parts[0].tensors():
        ts = [getattr(p, name) for p in parts]
        if name in ("ctx", "ctx_mask"):
            ts = [_pad_to(t, n_ctx) for t in ts]
        out[name] = torch.cat(ts, 0)
    return HMEFFeatures.from_tensors(out)


# Frozen features are a pure function of (frozen weights, scene): Stage 3, RL and eval of one run
# all need them for the same scenes. Within one process (the quickstart runs every step in one)
# they are computed once: memo[sha256 of the frozen weights][scene_key] = that scene's row (CPU).
_FEATURE_MEMO: dict[str, dict[str, HMEFFeatures]] = {}


def frozen_key(*models: Any) -> str | None:
    """sha256 of the models' weights and buffers (cached on each module); None if any is not an nn.Module."""
    import hashlib

    h = hashlib.sha256()
    for m in models:
        if not isinstance(m, nn.Module):
            return None
        key = getattr(m, "_frozen_sha256", None)
        if key is None:
            hm = hashlib.sha256(type(m).__name__.encode())
            for name, t in m.state_dict().items():
                hm.update(name.encode())
                hm.update(t.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
            key = hm.hexdigest()
            m._frozen_sha256 = key  # frozen models only: their weights never change after this
        h.update(key.encode())
    return h.hexdigest()


def scene_key(s: Any) -> str:
    """Memo key of a Scene / Observation: its id plus a checksum of what the frozen models read
    (two data sets may reuse an id, tests' synthetic scenes do)."""
    import numpy as np

    crc = 0
    for name in ("history", "velocity", "acceleration", "history_frames"):
        crc = zlib.crc32(memoryview(np.ascontiguousarray(getattr(s, name))).cast("B"), crc)
    return f"{public_id(s.scene_id)}:{s.command}:{crc:08x}"  # a Scene and its Observation share one key


def _memo_for(vlm, teachers) -> dict[str, HMEFFeatures] | None:
    key = frozen_key(vlm, teachers)
    return None if key is None else _FEATURE_MEMO.setdefault(key, {})


def _remember(memo: dict[str, HMEFFeatures], ids: Sequence[str], feats: HMEFFeatures) -> None:
    cpu = feats.to("cpu")
    for i, sid in enumerate(ids):
        memo[sid] = cpu.index(slice(i, i + 1))


def clear_feature_memo() -> None:
    """Forget every memoised frozen feature (frees their memory)."""
    _FEATURE_MEMO.clear()


def compute_features_for(scenes, vlm, teachers, batch_size: int, device: str, desc: str = "features") -> HMEFFeatures:
    """Frozen features of ``scenes`` in batches (CPU tensors), in scene order (Stage 3 and RL).

    The frozen models read each scene's :class:`~coworld_rl.types.Observation` only (the planner
    input contract), so training features and planning features come from the same t0 data.
    Scenes these frozen weights already saw in this process come from the memo.
    """
    from tqdm.auto import tqdm

    memo = _memo_for(vlm, teachers)
    keys = [scene_key(s) for s in scenes]
    todo = [s for s, k in zip(scenes, keys) if memo is None or k not in memo]
    parts = []
    for batch in tqdm(
        iterate_batches(observe(todo), batch_size), total=-(-len(todo) // batch_size), desc=desc, leave=False
    ):
        feats = compute_features(vlm, teachers, batch.to(device)).to("cpu")
        if memo is None:
            parts.append(feats)
        else:
            _remember(memo, [scene_key(s) for s in batch.scenes], feats)
    return concat_features(parts if memo is None else [memo[k] for k in keys])


def input_dims(feats: HMEFFeatures) -> InputDims:
    """Infer :class:`InputDims` from one batch of features (empty groups and sources left out)."""
    experts = tuple(e for e in EXPERTS if getattr(feats, e).shape[1] > 0)
    sources = tuple(
        s for s, t in (("vlm", feats.ctx), ("jepa", feats.jepa), ("geo", feats.geo_scene)) if t.shape[1] > 0
    )
    d_vlm = next((getattr(feats, e).shape[-1] for e in EXPERTS if getattr(feats, e).shape[-1] > 0), feats.ctx.shape[-1])
    return InputDims(
        d_vlm=int(d_vlm),
        d_jepa=int(feats.jepa.shape[-1]) or 1,
        d_geo=int(feats.geo_scene.shape[-1]) or 1,
        experts=experts,
        scene_sources=sources,
    )
