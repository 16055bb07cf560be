"""The trainable Stage 3 network :class:`HMEF`: scene / expert / ego conditioning, the denoiser with
per-expert heads and α-fusion, the deterministic Euler ODE sampler and the training loss
(flow convention and chain modes: see :mod:`coworld_rl.models.hmef`)."""

from __future__ import annotations

import contextlib
import dataclasses
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from coworld_rl.models.hmef.config import AE_BRANCH, AE_PLANNERS, EXPERTS, SCENE_SOURCES, HMEFConfig, InputDims
from coworld_rl.models.hmef.features import HMEFFeatures
from coworld_rl.models.hmef.layers import (
    ActionNormalizer,
    ExpertEncoder,
    JointBlock,
    PerceiverCompressor,
    _mlp,
    _modulate,
    timestep_embedding,
)
from coworld_rl.sealed import noise_key
from coworld_rl.types import H_HIST, POSE_DIM, T_PLAN

# Fixed input scales for the ego MLPs (metres, m/s, m/s^2): keep raw telemetry near unit range.
_HIST_SCALE, _VEL_SCALE, _ACC_SCALE = 30.0, 20.0, 3.0
_N_COMMANDS = 4


@dataclass
class Condition:
    """Per-scene conditioning, computed once by :meth:`HMEF.encode_condition` and reused for every
    denoising step and every sample of a group. ``scene (B, Lc, d)`` the clean stream C,
    ``expert (B, E, T, d)`` the per-step expert features F_{e,t}, ``ego (B, d)`` the fused ego vector;
    ``scene_mask (B, Lc)`` bool, True = real token (only ``ae-seq``'s uncompressed C has padding; None
    elsewhere)."""

    scene: torch.Tensor
    expert: torch.Tensor
    ego: torch.Tensor
    scene_mask: torch.Tensor | None = None

    @property
    def batch_size(self) -> int:
        return int(self.ego.shape[0])

    def repeat_interleave(self, g: int) -> Condition:
        """Scene b -> rows b·g … b·g+g−1 (for G samples per scene)."""
        return Condition(
            *(
                None if t is None else t.repeat_interleave(g, 0)
                for t in (self.scene, self.expert, self.ego, self.scene_mask)
            )
        )

    def index(self, idx) -> Condition:
        return Condition(*(None if t is None else t[idx] for t in (self.scene, self.expert, self.ego, self.scene_mask)))


@contextlib.contextmanager
def row_exact(model: HMEF):
    """Within the block, ``model`` computes each row of a batch bit for bit as a batch of one would
    (a plan then does not depend on the batch it was planned in; the closed-loop driver plans every
    live episode at once and must give the one-episode driver's rows). Only the ``(B, d)`` matmuls of
    the ego MLPs and the τ embedding differ: at B = 1 torch takes another kernel (tested).
    The ego MLPs then run row by row; one shared τ is embedded once and broadcast."""
    was = model.row_exact
    model.row_exact = True
    try:
        yield model
    finally:
        model.row_exact = was


@dataclass
class StepOutput:
    """What one denoising step exposes (normalised action space, τ convention, see module doc).

    ``x0_fused (B, T, 3)`` Ā = Σ α_e Â_e; ``velocity (B, T, 3)`` the step's velocity dx/dτ:
    shared chain ``(Ā − x_τ)/(1−τ)``, per-expert chain the α-weighted mean of the expert
    velocities; ``x0_per_expert (B, E, T, 3)``; ``velocity_per_expert (B, E, T, 3)``
    ``(Â_e − x_{τ,e})/(1−τ)``; ``tau (B,)``.
    """

    x0_fused: torch.Tensor
    velocity: torch.Tensor
    x0_per_expert: torch.Tensor
    velocity_per_expert: torch.Tensor
    tau: torch.Tensor


def time_grid(steps: int, device=None) -> torch.Tensor:
    """(K+1,) uniform τ grid 0 = τ_0 < … < τ_K = 1; step k evaluates the model at τ_k."""
    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}")
    return torch.linspace(0.0, 1.0, steps + 1, device=device)


def scene_noise(scene_ids: Sequence[str], seed: int, shape: tuple[int, ...], device=None) -> torch.Tensor:
    """(B, *shape) standard normal noise, one seeded generator per scene (crc32 of its id + seed),
    so a scene's plan does not depend on which batch it was planned in. An Observation's opaque id
    seeds as the scene id it was minted from (:func:`~coworld_rl.sealed.noise_key`): a scene
    draws the same noise as a planner's Observation as it does as a Scene."""
    out = []
    for sid in scene_ids:
        g = torch.Generator().manual_seed((zlib.crc32(noise_key(sid).encode()) * 1000003 + int(seed)) % (2**63))
        out.append(torch.randn(shape, generator=g))
    return torch.stack(out).to(device)


class HMEF(nn.Module):
    """The trainable Stage 3 network on top of frozen features (:class:`HMEFFeatures`)."""

    row_exact = False
    """Compute every row as a batch of one would (set by :func:`row_exact`; off: the plain batched ops)."""

    def __init__(self, cfg: HMEFConfig, dims: InputDims, horizon: int = T_PLAN):
        super().__init__()
        self.cfg, self.dims, self.horizon = cfg, dims, horizon
        if cfg.planner in AE_PLANNERS:  # one branch on the VLM's hidden states (see HMEFConfig.planner)
            self.experts, self.sources = (AE_BRANCH,), ("vlm",)
        else:
            self.experts = tuple(e for e in cfg.experts if e in dims.experts)
            self.sources = tuple(s for s in cfg.scene_sources if s in dims.scene_sources)
        if not self.experts:
            raise ValueError(f"HMEF: no active expert (config {cfg.experts}, Stage 2 provides {dims.experts})")
        d = cfg.d_model
        d_src = {"vlm": dims.d_vlm, "jepa": dims.d_jepa, "geo": dims.d_geo}
        # the action expert's one source gets as many latents as HMEF's sources together: the same width of C
        n_lat = cfg.n_latents * (len(SCENE_SOURCES) if cfg.planner == "ae" else 1)
        self.perceivers = nn.ModuleDict(
            {
                s: PerceiverCompressor(
                    d_src[s], d, n_lat, cfg.n_heads, cfg.perceiver_layers, cfg.mlp_ratio, cfg.dropout
                )
                for s in self.sources
                if cfg.planner != "ae-seq"
            }
        )
        # ae-seq: no compression, each VLM token projected to the model width
        self.seq_in = (
            nn.Sequential(nn.LayerNorm(dims.d_vlm), nn.Linear(dims.d_vlm, d)) if cfg.planner == "ae-seq" else None
        )
        self.source_emb = nn.Parameter(torch.randn(max(len(self.sources), 1), 1, d) * 0.02)
        self.expert_enc = nn.ModuleDict(
            {e: ExpertEncoder(dims.d_vlm, cfg, horizon) for e in self.experts if e in EXPERTS}
        )
        self.hist_mlp = _mlp(H_HIST * POSE_DIM, d, d)
        self.status_mlp = _mlp(2 + 2 + _N_COMMANDS, d, d)
        self.ego_fuse = _mlp(2 * d, d, d)
        self.act_in = nn.Linear(POSE_DIM, d)
        self.t_mlp = _mlp(d, d, d)
        self.step_pos = nn.Parameter(torch.randn(horizon, d) * 0.02)
        self.expert_emb = nn.Parameter(torch.randn(len(self.experts), d) * 0.02)
        self.r_norm = nn.LayerNorm(d)
        self.blocks = nn.ModuleList(JointBlock(d, cfg.n_heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.n_layers))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False)
        self.final_ada = nn.Linear(d, 2 * d)
        nn.init.zeros_(self.final_ada.weight)
        nn.init.zeros_(self.final_ada.bias)
        self.heads = nn.ModuleDict({e: nn.Linear(d, POSE_DIM) for e in self.experts})
        self.fusion_logits = nn.Parameter(torch.zeros(len(self.experts)))  # w_raw; α uniform at init
        self.normalizer = ActionNormalizer(horizon)

    @property
    def dtype(self) -> torch.dtype:
        """Parameter dtype; inputs are cast to it (float32 by default, float64 after ``.double()``)."""
        return self.act_in.weight.dtype

    # ------------------------------------------------------------------------------ fusion
    @property
    def alpha(self) -> torch.Tensor:
        """(E,) fusion weights α = softmax(scale · w_raw), ordered as :attr:`experts`."""
        return torch.softmax(self.cfg.fusion_logit_scale * self.fusion_logits, 0)

    def alpha_dict(self) -> dict[str, float]:
        return {e: float(a) for e, a in zip(self.experts, self.alpha.detach().cpu())}

    def fuse(self, per_expert: torch.Tensor) -> torch.Tensor:
        """(B, E, T, 3) -> (B, T, 3) Σ_e α_e · x_e."""
        return torch.einsum("e,betd->btd", self.alpha.to(per_expert.dtype), per_expert)

    # ------------------------------------------------------------------------------ conditioning
    def _vlm_tokens(self, feats: HMEFFeatures) -> tuple[torch.Tensor, torch.Tensor | None]:
        """The VLM scene source: HMEF reads the non-action context; the action expert reads the
        whole hidden-state sequence, context then every expert group (B, L_ctx + Σ n_e, d_vlm)."""
        if self.cfg.planner not in AE_PLANNERS:
            return feats.ctx, feats.ctx_mask
        groups = [getattr(feats, e) for e in EXPERTS]
        tok = torch.cat([feats.ctx, *groups], 1)
        ones = feats.ctx_mask.new_ones(feats.batch_size, tok.shape[1] - feats.ctx.shape[1])
        return tok, torch.cat([feats.ctx_mask, ones], 1)

    def encode_condition(self, feats: HMEFFeatures) -> Condition:
        """Frozen features -> :class:`Condition` (everything that does not depend on x_τ or τ)."""
        b = feats.batch_size
        if self.row_exact and b > 1:  # once per plan, so row by row costs little
            rows = [self.encode_condition(feats.index(slice(i, i + 1))) for i in range(b)]
            return Condition(
                *(
                    None if t[0] is None else torch.cat(t)
                    for t in zip(*((c.scene, c.expert, c.ego, c.scene_mask) for c in rows))
                )
            )
        scene, scene_mask = [], None
        if self.seq_in is not None:  # ae-seq: C is the VLM sequence itself, its padding masked
            tok, scene_mask = self._vlm_tokens(feats)
            scene.append(self.seq_in(tok.to(self.dtype)) + self.source_emb[0])
            scene_mask = scene_mask.bool()
        for i, s in enumerate(s for s in self.sources if s in self.perceivers):
            tok, mask = {"vlm": self._vlm_tokens(feats), "jepa": (feats.jepa, None), "geo": (feats.geo_scene, None)}[s]
            if tok.shape[1] == 0:
                raise ValueError(f"HMEF: scene source {s!r} has no tokens but the model was built with it")
            scene.append(self.perceivers[s](tok.to(self.dtype), mask) + self.source_emb[i])
        if not scene:  # no scene source enabled: C is one learned null token per scene
            scene.append(self.source_emb[0].expand(b, 1, -1))
        expert = []
        for e in self.experts:
            if e == AE_BRANCH:  # no per-step expert features: the pose stream reads the scene stream only
                expert.append(scene[0].new_zeros(b, self.horizon, self.cfg.d_model))
                continue
            tok = getattr(feats, e)
            if tok.shape[1] == 0:
                raise ValueError(f"HMEF: expert group {e!r} is empty but the model was built with it")
            expert.append(self.expert_enc[e](tok.to(self.dtype)))
        dt = self.dtype
        history = feats.history if self.cfg.history == "full" else torch.zeros_like(feats.history)
        hist_in = (history.to(dt) / _HIST_SCALE).flatten(1)
        status_in = torch.cat(
            [
                feats.velocity.to(dt) / _VEL_SCALE,
                feats.acceleration.to(dt) / _ACC_SCALE,
                F.one_hot(feats.command.long().clamp(0, _N_COMMANDS - 1), _N_COMMANDS).to(dt),
            ],
            -1,
        )

        ego = self.ego_fuse(torch.cat([self.hist_mlp(hist_in), self.status_mlp(status_in)], -1))
        return Condition(torch.cat(scene, 1), torch.stack(expert, 1), ego, scene_mask)

    # ------------------------------------------------------------------------------ denoiser
    def predict_x0(self, x: torch.Tensor, tau: torch.Tensor, cond: Condition) -> torch.Tensor:
        """Per-expert clean predictions Â_e.

        ``x (B, T, 3)`` (shared chain) or ``(B, E, T, 3)`` (per-expert chain) normalised noisy
        actions; ``tau (B,)`` or scalar; returns ``(B, E, T, 3)``.
        """
        b, e_n, t_n = cond.batch_size, len(self.experts), self.horizon
        if x.ndim == 3:
            x = x.unsqueeze(1).expand(-1, e_n, -1, -1)
        if x.shape != (b, e_n, t_n, POSE_DIM):
            raise ValueError(
                f"HMEF.predict_x0: x has shape {tuple(x.shape)}, expected ({b}, [{e_n},] {t_n}, {POSE_DIM})"
            )
        tau = torch.as_tensor(tau, dtype=self.dtype, device=x.device)
        tau = tau.expand(b) if tau.ndim == 0 else tau
        if self.row_exact and b > 1:
            if not bool((tau == tau[0]).all()):  # one row at a time, each as a batch of one
                return torch.cat(
                    [self.predict_x0(x[i : i + 1], tau[i : i + 1], cond.index(slice(i, i + 1))) for i in range(b)]
                )
            tau = tau[:1]  # one shared τ: its (1, d) embedding and modulations broadcast over the rows
        temb = self.t_mlp(timestep_embedding(tau, self.cfg.d_model))
        r = (
            self.act_in(x.to(self.dtype))
            + cond.expert
            + cond.ego[:, None, None]
            + temb[:, None, None]
            + self.step_pos[None, None]
            + self.expert_emb[None, :, None]
        )
        r = self.r_norm(r).reshape(b, e_n * t_n, -1)
        c = cond.scene
        for blk in self.blocks:
            c, r = blk(c, r, temb, cond.scene_mask)
        shift, scale = self.final_ada(F.silu(temb)).chunk(2, -1)
        r = _modulate(self.final_norm(r), shift, scale).reshape(b, e_n, t_n, -1)
        return torch.stack([self.heads[e](r[:, i]) for i, e in enumerate(self.experts)], 1)

    def denoise_step(self, x: torch.Tensor, tau: torch.Tensor | float, cond: Condition) -> StepOutput:
        """One model evaluation at (x_τ, τ): fused clean prediction and velocity (see :class:`StepOutput`).

        ``x (B, T, 3)`` shared chain or ``(B, E, T, 3)`` per-expert chain; ``tau`` in [0, 1).
        """
        tau_b = torch.as_tensor(tau, dtype=self.dtype, device=x.device)
        tau_b = tau_b.expand(x.shape[0]) if tau_b.ndim == 0 else tau_b
        if (tau_b >= 1).any() or (tau_b < 0).any():
            raise ValueError("denoise_step: tau must lie in [0, 1)")
        x0 = self.predict_x0(x, tau_b, cond)
        fused = self.fuse(x0)
        inv = (1.0 / (1.0 - tau_b))[:, None, None]
        xe = x.unsqueeze(1) if x.ndim == 3 else x
        v_e = (x0 - xe) * inv[:, None]
        v = (fused - x) * inv if x.ndim == 3 else self.fuse(v_e)
        return StepOutput(fused, v, x0, v_e, tau_b)

    @torch.no_grad()
    def sample_from_condition(
        self, cond: Condition, noise: torch.Tensor, steps: int | None = None, return_chain: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Deterministic Euler ODE from ``noise`` (B, T, 3) [shared] or (B, E, T, 3) [per_expert].

        Returns ``traj (B, T, 3)`` denormalised (ego frame, metres / rad) and, if asked,
        ``chain (B, K+1, T, 3)`` (or ``(B, K+1, E, T, 3)``) of normalised states x_{τ_0} … x_{τ_K}.
        """
        grid = time_grid(steps or self.cfg.steps, noise.device)
        x, chain = noise.float(), [noise.float()]
        for k in range(len(grid) - 1):
            out = self.denoise_step(x, grid[k], cond)
            x = x + (grid[k + 1] - grid[k]) * (out.velocity if x.ndim == 3 else out.velocity_per_expert)
            chain.append(x)
        final = x if x.ndim == 3 else self.fuse(x)
        return self.normalizer.denormalize(final), (torch.stack(chain, 1) if return_chain else None)

    def noise_shape(self) -> tuple[int, ...]:
        """Shape of one scene's initial noise for the configured chain mode."""
        return ((len(self.experts),) if self.cfg.chain == "per_expert" else ()) + (self.horizon, POSE_DIM)

    # ------------------------------------------------------------------------------ training
    def drop_ego(self, feats: HMEFFeatures, generator: torch.Generator | None = None) -> HMEFFeatures:
        """In training mode, ``feats`` with the ego inputs zeroed per sample as ``history_dropout`` and
        ``state_dropout`` say (no random draw at all when both are 0, so the default training step is
        unchanged); in eval mode ``feats`` itself."""
        cfg = self.cfg
        if not self.training or (cfg.history_dropout <= 0 and cfg.state_dropout <= 0):
            return feats
        b, dev = feats.batch_size, feats.history.device

        def keep(p: float) -> torch.Tensor:
            u = torch.rand(b, generator=generator, device=dev) if generator is not None else torch.rand(b, device=dev)
            return (u >= p).to(feats.history.dtype)

        changes = {}
        if cfg.history_dropout > 0:
            changes["history"] = feats.history * keep(cfg.history_dropout)[:, None, None]
        if cfg.state_dropout > 0:
            changes["velocity"] = feats.velocity * keep(cfg.state_dropout)[:, None]
            changes["acceleration"] = feats.acceleration * keep(cfg.state_dropout)[:, None]
        return dataclasses.replace(feats, **changes)

    def loss(
        self,
        feats: HMEFFeatures,
        future: torch.Tensor,
        generator: torch.Generator | None = None,
        weight: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """L_act = L_diff + λ_fusion · ‖Σ_e α_e sg(Â_e) − A_norm‖² for ``future (B, T, 3)`` ground truth.

        ``weight (B,)``: optional per-scene weights of L_diff (a weighted mean over the batch; None is
        the plain mean). In training mode the ego inputs go through :meth:`drop_ego` first.

        Returns ``loss_diff``, ``loss_fusion`` (the weighted fusion term; its gradient reaches only
        the fusion logits), and diagnostics: the unweighted fused MSE, per-expert MSEs, α per expert.
        """
        a = self.normalizer.normalize(future.float())
        b = a.shape[0]
        n = (
            torch.randn(b, generator=generator, device=a.device)
            if generator is not None
            else torch.randn(b, device=a.device)
        )
        tau = torch.sigmoid(self.cfg.tau_mean + self.cfg.tau_std * n)
        eps = (
            torch.randn(a.shape, generator=generator, device=a.device) if generator is not None else torch.randn_like(a)
        )
        x = (1 - tau)[:, None, None] * eps + tau[:, None, None] * a
        x0 = self.predict_x0(x, tau, self.encode_condition(self.drop_ego(feats, generator)))  # (B, E, T, 3)
        if weight is None:
            per_expert = ((x0 - a[:, None]) ** 2).mean((0, 2, 3))  # (E,)
        else:  # per-scene weights (B,), e.g. Stage 3's copycat weighting; mean 1 keeps the loss scale
            w = weight.to(x0)
            per_expert = (((x0 - a[:, None]) ** 2).mean((2, 3)) * w[:, None]).sum(0) / w.sum()
        fused_mse = ((self.fuse(x0.detach()) - a) ** 2).mean()
        out = {
            "loss_diff": per_expert.mean(),
            "loss_fusion": self.cfg.lambda_fusion * fused_mse,
            "fused_mse": fused_mse.detach(),
        }
        for e, m, al in zip(self.experts, per_expert.detach(), self.alpha.detach()):
            out[f"mse_{e}"] = m
            out[f"alpha_{e}"] = al
        return out
