"""Stage 2 objective (paper §3.3, eq. for L_sem, L_geo, L_dyn, L_traj, L_total).

::

    L_sem  = λ_l1·SmoothL1(Ẑ_sem, Z_sem) + λ_cos·(1 − cos(Ẑ_sem, Z_sem)),
             Ẑ_sem = P_sem(H_sem), Z_sem = Pool(E_jepa(o_fut))
    L_geo  = MSE(Ẑ_geo, Z_geo),  Ẑ_geo = P_geo(H_geo), Z_geo = Pool(E_geo(o_fut))
    L_dyn  = L_flow(world model | z_hist, z_fut; cond = P_dyn(H_dyn))  (the world model trains with it)
    L_traj = MSE(Φ(H_traj[−1]), normalise(A_{t+1:t+T}))
    L      = w_dyn·L_dyn + w_sem·L_sem + w_geo·L_geo + w_traj·L_traj

Pooling: :func:`coworld_rl.models.teachers.pool_tokens` turns the (F, n_tok) dense features of the
8 future frames into exactly n_sem / n_geo tokens (time-ordered; with 16 tokens, token 2k / 2k+1 is
the front / rear half of future frame k). Targets never change during Stage 2 (frozen teachers), so
:class:`TargetCache` computes them once per scene, can keep them on disk, and standardises them per
(token, dim) with training-set statistics (see :meth:`TargetCache.fit_standardiser`).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from coworld_rl.data import iterate_batches, write_tensor_cache
from coworld_rl.models.teachers import Teachers, pool_tokens
from coworld_rl.models.vlm.model import ExpertVLM


@dataclass
class Stage2LossConfig:
    """Weights of the Stage 2 objective (paper defaults)."""

    w_dyn: float = 1.0
    """Weight of the world-model flow loss on H_dyn."""
    w_sem: float = 0.1
    """Weight of the JEPA alignment of H_sem."""
    w_geo: float = 0.1
    """Weight of the geometry alignment of H_geo."""
    w_traj: float = 1.0
    """Weight of the trajectory regression on H_traj[-1]."""
    lambda_l1: float = 1.0
    """SmoothL1 share of L_sem."""
    lambda_cos: float = 1.0
    """(1 - cos) share of L_sem."""

    def __post_init__(self) -> None:
        for name in ("w_dyn", "w_sem", "w_geo", "w_traj", "lambda_l1", "lambda_cos"):
            if getattr(self, name) < 0:
                raise ValueError(f"Stage2LossConfig.{name} must be >= 0, got {getattr(self, name)}")


class TargetCache:
    """Pooled teacher targets per scene id: ``sem (n_sem, d_jepa)`` and ``geo (n_geo, d_geo)``.

    Saved as one safetensors file (keys ``sem/<scene_id>``, ``geo/<scene_id>``) with a JSON key
    ``__meta__`` describing the teachers checkpoint and token counts; a file that does not match
    is recomputed, never silently reused.
    """

    def __init__(self, teachers: Teachers, n_sem: int, n_geo: int, meta: dict[str, Any]):
        self.teachers, self.n_sem, self.n_geo = teachers, n_sem, n_geo
        self.meta = dict(meta, n_sem=n_sem, n_geo=n_geo)
        self.sem: dict[str, Tensor] = {}
        self.geo: dict[str, Tensor] = {}
        self.stats: dict[str, tuple[Tensor, Tensor]] = {}

    @torch.no_grad()
    def compute(self, batch) -> tuple[Tensor | None, Tensor | None]:
        """Targets of a SceneBatch from its future frames: ``(B, n_sem, d_jepa)``, ``(B, n_geo, d_geo)``."""
        dev = next(self.teachers.parameters()).device
        fut = batch.future_frames.to(dev)
        sem = pool_tokens(self.teachers.jepa_tokens(fut), self.n_sem) if self.n_sem else None
        geo = pool_tokens(self.teachers.geo_tokens(fut), self.n_geo) if self.n_geo else None
        return sem, geo

    def fill(self, scenes: Sequence, chunk: int = 32, path: Path | None = None) -> TargetCache:
        """Compute (or load from ``path``) the targets of ``scenes``; writes ``path`` when given."""
        if path is not None and Path(path).is_file() and self._load(Path(path)):
            missing = [s for s in scenes if s.scene_id not in self.sem and s.scene_id not in self.geo]
        else:
            missing = list(scenes)
        for batch in iterate_batches(missing, chunk):
            sem, geo = self.compute(batch)
            for i, s in enumerate(batch.scenes):
                if sem is not None:
                    self.sem[s.scene_id] = sem[i].cpu()
                if geo is not None:
                    self.geo[s.scene_id] = geo[i].cpu()
        if path is not None and missing:
            self._save(Path(path))
        self.fit_standardiser()
        return self

    def fit_standardiser(self) -> None:
        """Per (token, dim) mean / std of the cached targets over the training scenes.

        Pooled teacher features of different scenes share a large common component (cos ≈ 0.99
        between scenes on our top-down frames), so raw targets are nearly matched by a constant.
        Aligning to standardised targets keeps the objective about what differs between scenes."""
        for g in ("sem", "geo"):
            table = getattr(self, g)
            if table:
                z = torch.stack(list(table.values()))
                self.stats[g] = (z.mean(0), z.std(0).clamp_min(1e-3))

    def _standardise(self, g: str, z: Tensor) -> Tensor:
        if g not in self.stats:
            return z
        mean, std = self.stats[g]
        return (z - mean.to(z)) / std.to(z)

    def lookup(self, batch) -> tuple[Tensor | None, Tensor | None]:
        """Standardised targets of a batch, ``(B, n_sem, d_jepa)`` / ``(B, n_geo, d_geo)`` or None
        for a disabled group (computed on the spot for scenes not in the cache)."""
        ids = [s.scene_id for s in batch.scenes]
        if any((self.n_sem and i not in self.sem) or (self.n_geo and i not in self.geo) for i in ids):
            sem, geo = self.compute(batch)
        else:
            sem = torch.stack([self.sem[i] for i in ids]) if self.n_sem else None
            geo = torch.stack([self.geo[i] for i in ids]) if self.n_geo else None
        return (
            None if sem is None else self._standardise("sem", sem),
            None if geo is None else self._standardise("geo", geo),
        )

    def _save(self, path: Path) -> None:
        tensors = {f"sem/{k}": v for k, v in self.sem.items()} | {f"geo/{k}": v for k, v in self.geo.items()}
        write_tensor_cache(path, tensors, {"__meta__": json.dumps(self.meta, sort_keys=True)})

    def _load(self, path: Path) -> bool:
        from safetensors import safe_open

        with safe_open(str(path), "pt") as f:
            meta = json.loads((f.metadata() or {}).get("__meta__", "{}"))
            if meta != json.loads(json.dumps(self.meta, sort_keys=True)):
                return False
            for k in f.keys():
                group, sid = k.split("/", 1)
                getattr(self, group)[sid] = f.get_tensor(k)
        return True


class Stage2Model(nn.Module):
    """The trainable Stage 2 module: the VLM (``vlm.*``) and, with the dyn branch, the Stage 1 world
    model (``world_model.*``). The frozen teachers are held outside the module (not saved)."""

    def __init__(
        self,
        vlm: ExpertVLM,
        loss_cfg: Stage2LossConfig,
        targets: TargetCache | None = None,
        world_model: nn.Module | None = None,
    ):
        super().__init__()
        self.vlm = vlm
        self.loss_cfg = loss_cfg
        self.targets = targets
        self.world_model = world_model
        self._latents: dict[str, tuple[Tensor, Tensor]] = {}
        cfg = vlm.cfg
        if (cfg.use_sem or cfg.use_geo) and targets is None:
            raise ValueError("Stage 2: the sem/geo groups need teacher targets (pass --teachers DIR)")
        if cfg.use_dyn and world_model is None:
            raise ValueError("Stage 2: the dyn group needs the Stage 1 world model (pass --stage1 DIR)")

    @torch.no_grad()
    def latents(self, batch) -> tuple[Tensor, Tensor]:
        """World-model latents of the history / future frames, ``(B, C, H, h', w')`` / ``(B, C, T, h', w')``.

        The VAE is frozen, so each scene is encoded once and kept in memory (CPU)."""
        wm, cache = self.world_model, self._latents
        todo = [i for i, s in enumerate(batch.scenes) if s.scene_id not in cache]
        if todo:
            idx = torch.tensor(todo, device=batch.history_frames.device)
            zh = wm.encode_frames(batch.history_frames[idx])
            zf = wm.encode_frames(batch.future_frames[idx])
            for j, i in enumerate(todo):
                cache[batch.scenes[i].scene_id] = (zh[j].cpu(), zf[j].cpu())
        dev = batch.history_frames.device
        zh = torch.stack([cache[s.scene_id][0] for s in batch.scenes]).to(dev)
        zf = torch.stack([cache[s.scene_id][1] for s in batch.scenes]).to(dev)
        return zh, zf

    def add_latents(self, raw: dict[str, Tensor]) -> int:
        """Take precomputed raw clip latents (scene id -> ``(C, H + T, h', w')``, e.g. Stage 1's cache)
        into the latent cache, normalised and split as :meth:`latents` stores them; returns how many."""
        wm, n_hist = self.world_model, self.world_model.cfg.n_hist
        for sid, z in raw.items():
            z = wm.normalise(z[None].to(wm.latent_mean.device))[0].cpu()
            self._latents[sid] = (z[:, :n_hist], z[:, n_hist:])
        return len(raw)

    def loss(self, batch) -> dict[str, Tensor]:
        """Weighted ``loss_*`` terms of the enabled groups plus diagnostics (``traj_ade_m``, ``sem_cos``...)."""
        vlm, lc = self.vlm, self.loss_cfg
        dev = vlm.traj_mean.device
        batch = batch.to(dev)
        tok = vlm.expert_tokens(batch)
        out: dict[str, Tensor] = {}
        # trajectory: MSE in the normalised space, ADE in metres as a diagnostic
        pred_n = vlm.traj_normalised(tok)
        out["loss_traj"] = lc.w_traj * F.mse_loss(pred_n, vlm.normalise(batch.future))
        with torch.no_grad():
            out["traj_ade_m"] = (vlm.denormalise(pred_n)[..., :2] - batch.future[..., :2]).norm(dim=-1).mean()
        sem_t, geo_t = self.targets.lookup(batch) if self.targets is not None else (None, None)
        if vlm.cfg.use_sem:
            z_hat, z = vlm.sem_proj(tok.sem), sem_t.to(dev)
            cos = F.cosine_similarity(z_hat, z, dim=-1).mean()
            out["loss_sem"] = lc.w_sem * (lc.lambda_l1 * F.smooth_l1_loss(z_hat, z) + lc.lambda_cos * (1 - cos))
            out["sem_cos"] = cos.detach()
        if vlm.cfg.use_geo:
            z_hat, z = vlm.geo_proj(tok.geo), geo_t.to(dev)
            out["loss_geo"] = lc.w_geo * F.mse_loss(z_hat, z)
            out["geo_mse"] = F.mse_loss(z_hat, z).detach()
        if vlm.cfg.use_dyn:
            z_hist, z_fut = self.latents(batch)
            flow = self.world_model.flow_loss(z_hist, z_fut, vlm.dyn_proj(tok.dyn))
            out["loss_dyn"] = lc.w_dyn * flow["loss_flow"]
            out["dyn_flow"] = flow["loss_flow"].detach()
        return out
