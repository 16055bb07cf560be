"""Stage 3: the HMEF diffusion planner (hierarchical multi-expert fusion; paper §3.4, appendix A.2).

Data flow (shapes per scene batch; ``E`` active experts, ``T`` = 8 planned poses, ``d`` = HMEF width)::

    frozen Stage 2 VLM  -> expert tokens sem/geo/dyn/traj (B, n_e, d_vlm), ctx (B, L_ctx, d_vlm)
    frozen teachers     -> current-frame JEPA (B, n_j, d_jepa) and geometric (B, n_g, d_geo) tokens
                           (all bundled, ego state included, in :class:`HMEFFeatures`; cacheable)

    encode_condition:   one Perceiver per scene source -> C (B, Lc, d)       clean scene stream
                        per expert: proj -> bidirectional transformer -> per-step average -> F (B, E, T, d)
                        history MLP + status MLP -> fused ego vector (B, d)
    denoise_step(x_τ, τ):
                        R_{e,t} = W_a x_τ,t + F_{e,t} + ego + e_τ + pos_t + expert_e   (B, E·T, d)
                        two-stream blocks: joint attention over [C; R], stream-specific FFNs (adaLN on e_τ)
                        per-expert heads -> Â_e (B, E, T, 3);  Ā = Σ_e α_e Â_e, α = softmax(w)

Flow convention (paper eq. A_τ = (1−τ)·ε + τ·A_norm): τ = 0 is noise, τ = 1 is data. The model
predicts the clean trajectory; the velocity along τ is ``v = dA_τ/dτ = A − ε = (x̂0 − x_τ)/(1−τ)``.
Sampling integrates Euler steps on the uniform grid τ_k = k/K, k = 0..K (K = 5/10/20). In the
RL report's σ convention (σ = 1 − τ, ``v_σ = ε − x0``) the same quantities are σ = 1 − τ and
``v_σ = −velocity``.

Chains. By default (``chain="shared"``) the experts share ONE noisy chain: every expert reads the
same x_τ, each predicts Â_e, and the step moves along the velocity of the fused prediction Ā. This
gives one Markov chain in (T, 3) whose step means depend on all experts, which is what the RL
policy needs (one log-density per step, fusion is inside the mean). ``chain="per_expert"`` keeps
one chain per expert (x of shape (B, E, T, 3), each stepped with its own Â_e); the plan is the
α-fusion of the final states. Training is the same in both modes.

Everything in the action space is normalised to [−1, 1] per coordinate with ranges from the
training split (:class:`ActionNormalizer`, saved as buffers in the checkpoint).
"""

from __future__ import annotations

import json
import math
import zlib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from coworld_rl.types import H_HIST, POSE_DIM, T_PLAN

EXPERTS: tuple[str, ...] = ("sem", "geo", "dyn", "traj")
"""Expert groups, in the order used for α and per-expert outputs."""
SCENE_SOURCES: tuple[str, ...] = ("vlm", "jepa", "geo")
"""Scene-context sources: non-action VLM tokens, current-frame JEPA tokens, current-frame geometric tokens."""

# Fixed input scales for the ego MLPs (metres, m/s, m/s^2): keep raw telemetry near unit range.
_HIST_SCALE, _VEL_SCALE, _ACC_SCALE = 30.0, 20.0, 3.0
_N_COMMANDS = 4


# ============================================================================================ config
@dataclass
class HMEFConfig:
    """Architecture and diffusion settings of the HMEF planner."""

    d_model: int = 256
    """HMEF hidden width d."""
    n_heads: int = 8
    """Attention heads in every attention layer."""
    n_layers: int = 6
    """Two-stream joint-attention denoiser blocks."""
    expert_layers: int = 2
    """Layers of each expert-specific bidirectional transformer."""
    perceiver_layers: int = 1
    """Cross-attention layers of each Perceiver compressor."""
    n_latents: int = 16
    """Latent tokens per scene source after Perceiver compression (C has n_latents × sources tokens)."""
    mlp_ratio: float = 4.0
    """Feed-forward width as a multiple of d."""
    max_expert_tokens: int = 64
    """Largest expert group size accepted (size of the learned positional table)."""
    experts: tuple[str, ...] = EXPERTS
    """Expert branches to use; groups Stage 2 disabled are dropped when the model is built."""
    scene_sources: tuple[str, ...] = SCENE_SOURCES
    """Scene-context sources to compress into C; empty sources are dropped when built."""
    lambda_fusion: float = 1.0
    """Weight of the fusion loss ‖Σ α_e sg(Â_e) − A‖² (it only trains the fusion logits w)."""
    fusion_logit_scale: float = 1.0
    """w = scale · w_raw. Adam moves w_raw by ~lr per step whatever the gradient size, so this
    multiplies the fusion logits' effective learning rate (useful for short runs)."""
    tau_mean: float = 0.0
    """Logit-normal τ: τ = sigmoid(mean + std · n), n ~ N(0, 1)."""
    tau_std: float = 1.0
    """Logit-normal τ spread."""
    steps: int = 10
    """Euler denoising steps at inference (paper: 10; ablation 5/10/20)."""
    chain: str = "shared"
    """``shared``: one chain stepped with the fused prediction; ``per_expert``: one chain per expert."""
    norm_per_step: bool = True
    """Empirical ranges per (future step, coordinate) instead of one range per coordinate. Per step
    keeps the early poses' resolution (x spans ~0-10 m at 0.5 s but ~0-100 m at 4 s). Re-checked on
    val (tiny preset, 333 challenging val scenes, Stage 3 seeds 0 and 1 on one Stage 2): per-coordinate
    ranges (``--model.no-norm-per-step``) gave PDMS 70.5 vs 68.9, a paired episode-clustered
    difference of +1.6 [-1.5, +4.8]: not resolved, so the default stays."""
    norm_margin: float = 0.05
    """Ranges are widened by this fraction of their span on each side (headroom for test scenes)."""
    dropout: float = 0.0
    """Dropout in attention and feed-forward layers."""

    def __post_init__(self) -> None:
        self.experts, self.scene_sources = tuple(self.experts), tuple(self.scene_sources)
        if self.d_model % self.n_heads:
            raise ValueError(f"HMEFConfig.d_model={self.d_model} must be divisible by n_heads={self.n_heads}")
        for name in ("d_model", "n_heads", "n_layers", "expert_layers", "perceiver_layers", "n_latents", "steps",
                     "max_expert_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"HMEFConfig.{name} must be >= 1, got {getattr(self, name)}")
        bad = [e for e in self.experts if e not in EXPERTS]
        if bad or not self.experts or len(set(self.experts)) != len(self.experts):
            raise ValueError(f"HMEFConfig.experts={self.experts}: need distinct names from {EXPERTS}")
        bad = [s for s in self.scene_sources if s not in SCENE_SOURCES]
        if bad or len(set(self.scene_sources)) != len(self.scene_sources):
            raise ValueError(f"HMEFConfig.scene_sources={self.scene_sources}: need distinct names from {SCENE_SOURCES}")
        if self.chain not in ("shared", "per_expert"):
            raise ValueError(f"HMEFConfig.chain must be 'shared' or 'per_expert', got {self.chain!r}")
        if self.lambda_fusion < 0 or self.fusion_logit_scale <= 0 or self.tau_std <= 0 or self.norm_margin < 0:
            raise ValueError("HMEFConfig: lambda_fusion >= 0, fusion_logit_scale > 0, tau_std > 0, norm_margin >= 0 required")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"HMEFConfig.dropout must be in [0, 1), got {self.dropout}")


@dataclass
class InputDims:
    """Widths of the frozen inputs, fixed when the model is built from a Stage 2 checkpoint."""

    d_vlm: int
    """Width of the VLM hidden states (expert tokens and ctx)."""
    d_jepa: int
    """Width of the JEPA teacher tokens."""
    d_geo: int
    """Width of the geometry teacher tokens."""
    experts: tuple[str, ...]
    """Experts whose groups are non-empty in Stage 2 (∩ HMEFConfig.experts = the active branches)."""
    scene_sources: tuple[str, ...] = SCENE_SOURCES
    """Scene sources that carry tokens."""

    def __post_init__(self) -> None:
        self.experts, self.scene_sources = tuple(self.experts), tuple(self.scene_sources)
        for name in ("d_vlm", "d_jepa", "d_geo"):
            if getattr(self, name) < 1:
                raise ValueError(f"InputDims.{name} must be >= 1, got {getattr(self, name)}")


def tiny() -> HMEFConfig:
    """Small enough to train in minutes on 2 CPU cores."""
    # dropout 0.1 and fusion_logit_scale 10 were chosen before the val split existed. Re-checked on val
    # (333 challenging scenes, Stage 3 seeds 0 and 1; paired episode-clustered PDMS difference vs these
    # defaults, 68.9): dropout 0 +0.4 [-1.0, +1.8], fusion_logit_scale 1 -0.4 [-1.3, +0.4]. Neither is
    # resolved, so the defaults stay (dropout costs nothing in RL: sampling runs in exact mode).
    return HMEFConfig(d_model=64, n_heads=4, n_layers=2, expert_layers=1, perceiver_layers=1, n_latents=4,
                      mlp_ratio=2.0, fusion_logit_scale=10.0, dropout=0.1)


def full() -> HMEFConfig:
    """The paper-scale action expert network (GPU)."""
    return HMEFConfig(d_model=512, n_heads=8, n_layers=8, expert_layers=2, perceiver_layers=2, n_latents=32)


# ============================================================================================ inputs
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
    def from_tensors(cls, t: dict[str, torch.Tensor]) -> "HMEFFeatures":
        missing = [f.name for f in fields(cls) if f.name not in t]
        if missing:
            raise KeyError(f"HMEFFeatures: missing tensors {missing}")
        return cls(**{f.name: t[f.name] for f in fields(cls)})

    def index(self, idx) -> "HMEFFeatures":
        return HMEFFeatures(**{k: v[idx] for k, v in self.tensors().items()})

    def to(self, device) -> "HMEFFeatures":
        return HMEFFeatures(**{k: v.to(device) for k, v in self.tensors().items()})

    @property
    def batch_size(self) -> int:
        return int(self.history.shape[0])


def ego_from_batch(batch) -> dict[str, torch.Tensor]:
    """The ego fields of a :class:`~coworld_rl.data.SceneBatch` that HMEF reads."""
    return {"history": batch.history.float(), "velocity": batch.velocity.float(),
            "acceleration": batch.acceleration.float(), "command": batch.command.long()}


# ============================================================================================ normaliser
class ActionNormalizer(nn.Module):
    """Affine map of (x, y, ψ) trajectories to [−1, 1] with training-split ranges.

    Buffers ``lo``/``hi`` have shape (T, 3) (rows equal unless per-step ranges were asked for);
    they are part of the state dict, so the checkpoint carries them.
    """

    def __init__(self, horizon: int = T_PLAN):
        super().__init__()
        self.register_buffer("lo", -torch.ones(horizon, POSE_DIM))
        self.register_buffer("hi", torch.ones(horizon, POSE_DIM))
        self.register_buffer("fitted", torch.zeros((), dtype=torch.bool))

    @torch.no_grad()
    def fit(self, futures: torch.Tensor, per_step: bool = False, margin: float = 0.05, min_span: float = 1e-2) -> None:
        """Set ranges from ``futures (M, T, 3)`` (the training split's ground truth)."""
        if futures.ndim != 3 or futures.shape[1:] != self.lo.shape or futures.shape[0] < 1:
            raise ValueError(f"ActionNormalizer.fit: futures must be (M, {tuple(self.lo.shape)}), got {tuple(futures.shape)}")
        f = futures.float()
        lo = f.amin(0) if per_step else f.amin((0, 1)).expand_as(self.lo)
        hi = f.amax(0) if per_step else f.amax((0, 1)).expand_as(self.hi)
        mid, half = (hi + lo) / 2, ((hi - lo) / 2).clamp_min(min_span / 2) * (1 + 2 * margin)
        self.lo.copy_(mid - half)
        self.hi.copy_(mid + half)
        self.fitted.fill_(True)

    def normalize(self, a: torch.Tensor) -> torch.Tensor:
        """(…, T, 3) metres/radians -> (…, T, 3) in [−1, 1] for training-range inputs."""
        return 2 * (a - self.lo) / (self.hi - self.lo) - 1

    def denormalize(self, a: torch.Tensor) -> torch.Tensor:
        """Inverse of :meth:`normalize`."""
        return (a + 1) / 2 * (self.hi - self.lo) + self.lo


# ============================================================================================ layers
def _mlp(d_in: int, d_hidden: int, d_out: int, dropout: float = 0.0) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(d_hidden, d_out))


def timestep_embedding(tau: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """(B,) τ in [0, 1] -> (B, dim) sinusoidal features (τ scaled by 1000, as in DiT)."""
    half = dim // 2
    dt = tau.dtype if tau.is_floating_point() else torch.float32
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=tau.device, dtype=dt) / half)
    args = 1000.0 * tau.to(dt)[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], -1)
    return F.pad(emb, (0, dim - emb.shape[-1]))


class PerceiverCompressor(nn.Module):
    """Learnable queries cross-attend to a variable-length token set: (B, L, d_in) -> (B, n_latents, d).

    A learned null key is always present, so rows whose tokens are all masked stay finite.
    """

    def __init__(self, d_in: int, d: int, n_latents: int, n_heads: int, n_layers: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.proj = nn.Linear(d_in, d)
        self.queries = nn.Parameter(torch.randn(n_latents, d) * 0.02)
        self.null = nn.Parameter(torch.zeros(1, 1, d))
        self.layers = nn.ModuleList()
        for _ in range(n_layers):
            self.layers.append(nn.ModuleDict({
                "ln_q": nn.LayerNorm(d), "ln_kv": nn.LayerNorm(d),
                "attn": nn.MultiheadAttention(d, n_heads, dropout=dropout, batch_first=True),
                "ln_ff": nn.LayerNorm(d), "ff": _mlp(d, int(d * mlp_ratio), d, dropout),
            }))
        self.out_norm = nn.LayerNorm(d)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        b = tokens.shape[0]
        kv = torch.cat([self.null.expand(b, 1, -1), self.proj(tokens)], 1)
        pad = None
        if mask is not None:
            pad = ~torch.cat([torch.ones(b, 1, dtype=torch.bool, device=mask.device), mask.bool()], 1)
        q = self.queries.unsqueeze(0).expand(b, -1, -1)
        for layer in self.layers:
            kvn = layer["ln_kv"](kv)
            q = q + layer["attn"](layer["ln_q"](q), kvn, kvn, key_padding_mask=pad, need_weights=False)[0]
            q = q + layer["ff"](layer["ln_ff"](q))
        return self.out_norm(q)


def step_assignment(n_tokens: int, horizon: int, device=None) -> torch.Tensor:
    """(T, n) row-stochastic matrix mapping expert tokens to future steps.

    n ≥ T: token i belongs to step ⌊i·T/n⌋ and tokens of one step are averaged.
    n < T: step t reads token ⌊t·n/T⌋ (tokens are spread over consecutive steps).
    """
    m = torch.zeros(horizon, n_tokens, device=device)
    if n_tokens >= horizon:
        m[torch.arange(n_tokens, device=device) * horizon // n_tokens, torch.arange(n_tokens, device=device)] = 1.0
    else:
        m[torch.arange(horizon, device=device), torch.arange(horizon, device=device) * n_tokens // horizon] = 1.0
    return m / m.sum(1, keepdim=True)


class ExpertEncoder(nn.Module):
    """One expert branch's token encoder: (B, n_e, d_vlm) -> per-step features F_e (B, T, d)."""

    def __init__(self, d_in: int, cfg: HMEFConfig, horizon: int):
        super().__init__()
        d = cfg.d_model
        self.horizon = horizon
        self.proj = nn.Linear(d_in, d)
        self.pos = nn.Parameter(torch.randn(cfg.max_expert_tokens, d) * 0.02)
        layer = nn.TransformerEncoderLayer(d, cfg.n_heads, int(d * cfg.mlp_ratio), cfg.dropout, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.encoder = nn.TransformerEncoder(layer, cfg.expert_layers, enable_nested_tensor=False)
        self.step_proj = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        n = tokens.shape[1]
        if n < 1 or n > self.pos.shape[0]:
            raise ValueError(f"ExpertEncoder: expert group has {n} tokens; need 1..{self.pos.shape[0]} (max_expert_tokens)")
        h = self.encoder(self.proj(tokens) + self.pos[:n])
        h = self.step_proj(h)
        return torch.einsum("tn,bnd->btd", step_assignment(n, self.horizon, tokens.device).to(h.dtype), h)


def _modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class JointBlock(nn.Module):
    """Two-stream block (MMDiT-style): separate QKV / out / FFN per stream, one joint attention over
    [C; R], adaLN-Zero modulation from the timestep embedding (so every block starts as identity)."""

    def __init__(self, d: int, n_heads: int, mlp_ratio: float, dropout: float):
        super().__init__()
        self.n_heads, self.dropout = n_heads, dropout
        self.streams = nn.ModuleDict()
        for s in ("c", "r"):
            ada = nn.Linear(d, 6 * d)
            nn.init.zeros_(ada.weight)
            nn.init.zeros_(ada.bias)
            self.streams[s] = nn.ModuleDict({
                "ln1": nn.LayerNorm(d, elementwise_affine=False), "qkv": nn.Linear(d, 3 * d), "out": nn.Linear(d, d),
                "ln2": nn.LayerNorm(d, elementwise_affine=False), "ff": _mlp(d, int(d * mlp_ratio), d, dropout),
                "ada": ada, "q_norm": nn.LayerNorm(d // n_heads), "k_norm": nn.LayerNorm(d // n_heads),
            })

    def forward(self, c: torch.Tensor, r: torch.Tensor, temb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, h = c.shape[0], self.n_heads
        mods, qs, ks, vs = {}, [], [], []
        for s, x in (("c", c), ("r", r)):
            p = self.streams[s]
            mods[s] = p["ada"](F.silu(temb)).chunk(6, -1)
            q, k, v = p["qkv"](_modulate(p["ln1"](x), mods[s][0], mods[s][1])).chunk(3, -1)
            q, k, v = (t.reshape(b, t.shape[1], h, -1).transpose(1, 2) for t in (q, k, v))
            qs.append(p["q_norm"](q)); ks.append(p["k_norm"](k)); vs.append(v)
        att = F.scaled_dot_product_attention(torch.cat(qs, 2), torch.cat(ks, 2), torch.cat(vs, 2),
                                             dropout_p=self.dropout if self.training else 0.0)
        att = att.transpose(1, 2).reshape(b, att.shape[2], -1)
        outs = []
        for s, x, a in (("c", c, att[:, :c.shape[1]]), ("r", r, att[:, c.shape[1]:])):
            p, m = self.streams[s], mods[s]
            x = x + m[2][:, None] * p["out"](a)
            x = x + m[5][:, None] * p["ff"](_modulate(p["ln2"](x), m[3], m[4]))
            outs.append(x)
        return outs[0], outs[1]


# ============================================================================================ the model
@dataclass
class Condition:
    """Per-scene conditioning, computed once by :meth:`HMEF.encode_condition` and reused for every
    denoising step and every sample of a group. ``scene (B, Lc, d)`` the clean stream C,
    ``expert (B, E, T, d)`` the per-step expert features F_{e,t}, ``ego (B, d)`` the fused ego vector."""

    scene: torch.Tensor
    expert: torch.Tensor
    ego: torch.Tensor

    @property
    def batch_size(self) -> int:
        return int(self.ego.shape[0])

    def repeat_interleave(self, g: int) -> "Condition":
        """Scene b -> rows b·g … b·g+g−1 (for G samples per scene)."""
        return Condition(*(t.repeat_interleave(g, 0) for t in (self.scene, self.expert, self.ego)))

    def index(self, idx) -> "Condition":
        return Condition(self.scene[idx], self.expert[idx], self.ego[idx])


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
    so a scene's plan does not depend on which batch it was planned in."""
    out = []
    for sid in scene_ids:
        g = torch.Generator().manual_seed((zlib.crc32(sid.encode()) * 1000003 + int(seed)) % (2**63))
        out.append(torch.randn(shape, generator=g))
    return torch.stack(out).to(device)


class HMEF(nn.Module):
    """The trainable Stage 3 network on top of frozen features (:class:`HMEFFeatures`)."""

    def __init__(self, cfg: HMEFConfig, dims: InputDims, horizon: int = T_PLAN):
        super().__init__()
        self.cfg, self.dims, self.horizon = cfg, dims, horizon
        self.experts = tuple(e for e in cfg.experts if e in dims.experts)
        self.sources = tuple(s for s in cfg.scene_sources if s in dims.scene_sources)
        if not self.experts:
            raise ValueError(f"HMEF: no active expert (config {cfg.experts}, Stage 2 provides {dims.experts})")
        d = cfg.d_model
        d_src = {"vlm": dims.d_vlm, "jepa": dims.d_jepa, "geo": dims.d_geo}
        self.perceivers = nn.ModuleDict({s: PerceiverCompressor(d_src[s], d, cfg.n_latents, cfg.n_heads,
                                                                cfg.perceiver_layers, cfg.mlp_ratio, cfg.dropout)
                                         for s in self.sources})
        self.source_emb = nn.Parameter(torch.randn(max(len(self.sources), 1), 1, d) * 0.02)
        self.expert_enc = nn.ModuleDict({e: ExpertEncoder(dims.d_vlm, cfg, horizon) for e in self.experts})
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
    def encode_condition(self, feats: HMEFFeatures) -> Condition:
        """Frozen features -> :class:`Condition` (everything that does not depend on x_τ or τ)."""
        b = feats.batch_size
        scene = []
        for i, s in enumerate(self.sources):
            tok, mask = {"vlm": (feats.ctx, feats.ctx_mask), "jepa": (feats.jepa, None), "geo": (feats.geo_scene, None)}[s]
            if tok.shape[1] == 0:
                raise ValueError(f"HMEF: scene source {s!r} has no tokens but the model was built with it")
            scene.append(self.perceivers[s](tok.to(self.dtype), mask) + self.source_emb[i])
        if not scene:  # no scene source enabled: C is one learned null token per scene
            scene.append(self.source_emb[0].expand(b, 1, -1))
        expert = []
        for e in self.experts:
            tok = getattr(feats, e)
            if tok.shape[1] == 0:
                raise ValueError(f"HMEF: expert group {e!r} is empty but the model was built with it")
            expert.append(self.expert_enc[e](tok.to(self.dtype)))
        dt = self.dtype
        hist = self.hist_mlp((feats.history.to(dt) / _HIST_SCALE).flatten(1))
        status = self.status_mlp(torch.cat([feats.velocity.to(dt) / _VEL_SCALE, feats.acceleration.to(dt) / _ACC_SCALE,
                                            F.one_hot(feats.command.long().clamp(0, _N_COMMANDS - 1), _N_COMMANDS).to(dt)], -1))
        ego = self.ego_fuse(torch.cat([hist, status], -1))
        return Condition(torch.cat(scene, 1), torch.stack(expert, 1), ego)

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
            raise ValueError(f"HMEF.predict_x0: x has shape {tuple(x.shape)}, expected ({b}, [{e_n},] {t_n}, {POSE_DIM})")
        tau = torch.as_tensor(tau, dtype=self.dtype, device=x.device)
        tau = tau.expand(b) if tau.ndim == 0 else tau
        temb = self.t_mlp(timestep_embedding(tau, self.cfg.d_model))
        r = (self.act_in(x.to(self.dtype)) + cond.expert + cond.ego[:, None, None] + temb[:, None, None]
             + self.step_pos[None, None] + self.expert_emb[None, :, None])
        r = self.r_norm(r).reshape(b, e_n * t_n, -1)
        c = cond.scene
        for blk in self.blocks:
            c, r = blk(c, r, temb)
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
    def sample_from_condition(self, cond: Condition, noise: torch.Tensor, steps: int | None = None,
                              return_chain: bool = False) -> tuple[torch.Tensor, torch.Tensor | None]:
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
    def loss(self, feats: HMEFFeatures, future: torch.Tensor, generator: torch.Generator | None = None) -> dict[str, torch.Tensor]:
        """L_act = L_diff + λ_fusion · ‖Σ_e α_e sg(Â_e) − A_norm‖² for ``future (B, T, 3)`` ground truth.

        Returns ``loss_diff``, ``loss_fusion`` (the weighted fusion term; its gradient reaches only
        the fusion logits), and diagnostics: the unweighted fused MSE, per-expert MSEs, α per expert.
        """
        a = self.normalizer.normalize(future.float())
        b = a.shape[0]
        n = torch.randn(b, generator=generator, device=a.device) if generator is not None else torch.randn(b, device=a.device)
        tau = torch.sigmoid(self.cfg.tau_mean + self.cfg.tau_std * n)
        eps = torch.randn(a.shape, generator=generator, device=a.device) if generator is not None else torch.randn_like(a)
        x = (1 - tau)[:, None, None] * eps + tau[:, None, None] * a
        x0 = self.predict_x0(x, tau, self.encode_condition(feats))  # (B, E, T, 3)
        per_expert = ((x0 - a[:, None]) ** 2).mean((0, 2, 3))  # (E,)
        fused_mse = ((self.fuse(x0.detach()) - a) ** 2).mean()
        out = {"loss_diff": per_expert.mean(), "loss_fusion": self.cfg.lambda_fusion * fused_mse, "fused_mse": fused_mse.detach()}
        for e, m, al in zip(self.experts, per_expert.detach(), self.alpha.detach()):
            out[f"mse_{e}"] = m
            out[f"alpha_{e}"] = al
        return out


# ============================================================================================ planner
class HMEFPlanner(nn.Module):
    """Frozen Stage 2 VLM + frozen teachers + the trainable :class:`HMEF` head: the Stage 3 planner.

    ``plan(batch) -> (B, T, 3)`` is deterministic (per-scene noise seeded by ``seed`` and the scene
    id); ``batch`` is a collated batch of :class:`~coworld_rl.types.Observation` s (``eval`` and the
    envs hand it nothing else; a Scene batch works too, only its t0 fields are read). The RL side uses :meth:`encode_condition`, :meth:`denoise_step` and :meth:`sample`.
    ``vlm`` / ``teachers`` may be ``None`` when only cached features are used.
    """

    def __init__(self, hmef: HMEF, vlm: Any = None, teachers: Any = None, seed: int = 0, steps: int | None = None):
        super().__init__()
        self.hmef, self.vlm, self.teachers = hmef, vlm, teachers
        self.seed, self.steps = int(seed), steps or hmef.cfg.steps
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
    def sample(self, batch, steps: int | None = None, generator: torch.Generator | None = None,
               return_chain: bool = True, noise: torch.Tensor | None = None):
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


@torch.no_grad()
def compute_features(vlm, teachers, batch) -> HMEFFeatures:
    """Frozen Stage 2 expert tokens and current-frame teacher tokens for a SceneBatch.

    ``vlm.expert_tokens(batch)`` gives sem/geo/dyn/traj/ctx/ctx_mask; the teachers read the current
    frame ``history_frames[:, -1:]`` (B, 1, 3, h, w) uint8 and return (B, 1, n, d).
    """
    if vlm is None or teachers is None:
        raise RuntimeError("HMEFPlanner: the frozen Stage 2 VLM and teachers are needed to compute features from scenes")
    tok = vlm.expert_tokens(batch)
    cur = batch.history_frames[:, -1:]
    jepa, geo = teachers.jepa_tokens(cur)[:, -1], teachers.geo_tokens(cur)[:, -1]
    return HMEFFeatures(sem=tok.sem, geo=tok.geo, dyn=tok.dyn, traj=tok.traj, ctx=tok.ctx, ctx_mask=tok.ctx_mask.bool(),
                        jepa=jepa, geo_scene=geo, **{k: v.to(tok.ctx.device) for k, v in ego_from_batch(batch).items()})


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
    return f"{s.scene_id}:{s.command}:{crc:08x}"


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

    from coworld_rl.data import iterate_batches
    from coworld_rl.types import observe

    memo = _memo_for(vlm, teachers)
    keys = [scene_key(s) for s in scenes]
    todo = [s for s, k in zip(scenes, keys) if memo is None or k not in memo]
    parts = []
    for batch in tqdm(iterate_batches(observe(todo), batch_size), total=-(-len(todo) // batch_size), desc=desc, leave=False):
        feats = compute_features(vlm, teachers, batch.to(device)).to("cpu")
        if memo is None:
            parts.append(feats)
        else:
            _remember(memo, [scene_key(s) for s in batch.scenes], feats)
    return concat_features(parts if memo is None else [memo[k] for k in keys])


def input_dims(feats: HMEFFeatures) -> InputDims:
    """Infer :class:`InputDims` from one batch of features (empty groups and sources left out)."""
    experts = tuple(e for e in EXPERTS if getattr(feats, e).shape[1] > 0)
    sources = tuple(s for s, t in (("vlm", feats.ctx), ("jepa", feats.jepa), ("geo", feats.geo_scene)) if t.shape[1] > 0)
    d_vlm = next((getattr(feats, e).shape[-1] for e in EXPERTS if getattr(feats, e).shape[-1] > 0), feats.ctx.shape[-1])
    return InputDims(d_vlm=int(d_vlm), d_jepa=int(feats.jepa.shape[-1]) or 1, d_geo=int(feats.geo_scene.shape[-1]) or 1,
                     experts=experts, scene_sources=sources)


# ============================================================================================ loading
def _dataclass_from_dict(cls, d: dict[str, Any]):
    known = {f.name for f in fields(cls)}
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in known})


def load_hmef(path: Path | str, device: str = "cpu") -> tuple[HMEF, dict[str, Any]]:
    """HMEF head from a stage3 checkpoint folder; returns (model, the checkpoint's config dict)."""
    from coworld_rl.checkpoint import find_checkpoint, load_checkpoint

    ckpt = load_checkpoint(find_checkpoint(path), stage="stage3")
    return _hmef_of(ckpt, device), ckpt.config


def _hmef_of(ckpt, device: str) -> HMEF:
    from coworld_rl.checkpoint import CheckpointError

    try:
        cfg = _dataclass_from_dict(HMEFConfig, ckpt.config["stage3"]["model"])
        dims = _dataclass_from_dict(InputDims, ckpt.config["inputs"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{ckpt.path / 'config.json'}: not a stage3 config (field 'stage3.model' / 'inputs'): {e}") from e
    model = HMEF(cfg, dims)
    state = {k[len("hmef."):] if k.startswith("hmef.") else k: v for k, v in ckpt.state_dict.items()}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{ckpt.path / 'model.safetensors'}: weights do not fit HMEF (missing {missing[:5]}, unexpected {unexpected[:5]})")
    if not bool(model.normalizer.fitted):
        raise CheckpointError(f"{ckpt.path}: the action normaliser was never fitted")
    return model.to(device).eval()


def frozen_parents(ckpt) -> dict[str, Path]:
    """The Stage 2 and teachers checkpoints a loaded Stage 3 checkpoint was trained on, found again
    when its run folder was moved or copied: first ``meta.json``'s parents of that stage (relative
    to the run, sha256-checked), then the absolute ``stage3.stage2`` / ``stage3.teachers`` of its
    config, then those paths below the run folder (``runs/NAME/stage2`` beside ``runs/NAME/stage3``)."""
    from coworld_rl.checkpoint import CheckpointError, find_checkpoint, locate_recorded

    def stage_of(p: Path) -> str | None:
        try:
            return json.loads((find_checkpoint(p) / "meta.json").read_text()).get("stage")
        except CheckpointError:
            return None

    parents = [Path(p) for p in (ckpt.meta.get("parent") or "").split(";") if p]
    run_root = ckpt.path.parent.parent  # runs/NAME for runs/NAME/stage3/checkpoint
    return {name: locate_recorded(ckpt.config["stage3"].get(name), f"stage3.{name}", ckpt.path / "config.json", run_root,
                                  prefer=[p for p in parents if p.exists() and stage_of(p) == name])
            for name in ("stage2", "teachers")}


def load_planner(path: Path | str, device: str = "cpu", steps: int | None = None, seed: int = 0) -> HMEFPlanner:
    """Registry entry for stage "stage3": HMEF head + the frozen Stage 2 VLM and teachers it was
    trained on (found by :func:`frozen_parents`, so a moved or copied run loads its own)."""
    from coworld_rl.checkpoint import find_checkpoint, load_checkpoint

    ckpt = load_checkpoint(find_checkpoint(path), stage="stage3")
    model, frozen = _hmef_of(ckpt, device), frozen_parents(ckpt)
    from coworld_rl.models.teachers import Teachers
    from coworld_rl.models.vlm import ExpertVLM

    vlm = ExpertVLM.from_checkpoint(frozen["stage2"], device=device)
    teachers = Teachers.from_checkpoint(frozen["teachers"], device=device)
    return HMEFPlanner(model, vlm, teachers, seed=seed, steps=steps).eval()
