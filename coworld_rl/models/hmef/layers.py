"""HMEF's network blocks: the action normaliser, the Perceiver compressor, the per-expert token
encoder and the two-stream joint-attention block (adaLN-Zero on the timestep embedding)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from coworld_rl.models.hmef.config import HMEFConfig
from coworld_rl.types import POSE_DIM, T_PLAN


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
            raise ValueError(
                f"ActionNormalizer.fit: futures must be (M, {tuple(self.lo.shape)}), got {tuple(futures.shape)}"
            )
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

    def __init__(
        self, d_in: int, d: int, n_latents: int, n_heads: int, n_layers: int, mlp_ratio: float, dropout: float
    ):
        super().__init__()
        self.proj = nn.Linear(d_in, d)
        self.queries = nn.Parameter(torch.randn(n_latents, d) * 0.02)
        self.null = nn.Parameter(torch.zeros(1, 1, d))
        self.layers = nn.ModuleList()
        for _ in range(n_layers):
            self.layers.append(
                nn.ModuleDict(
                    {
                        "ln_q": nn.LayerNorm(d),
                        "ln_kv": nn.LayerNorm(d),
                        "attn": nn.MultiheadAttention(d, n_heads, dropout=dropout, batch_first=True),
                        "ln_ff": nn.LayerNorm(d),
                        "ff": _mlp(d, int(d * mlp_ratio), d, dropout),
                    }
                )
            )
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
        layer = nn.TransformerEncoderLayer(
            d, cfg.n_heads, int(d * cfg.mlp_ratio), cfg.dropout, activation="gelu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, cfg.expert_layers, enable_nested_tensor=False)
        self.step_proj = nn.Sequential(nn.LayerNorm(d), nn.Linear(d, d))

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        n = tokens.shape[1]
        if n < 1 or n > self.pos.shape[0]:
            raise ValueError(
                f"ExpertEncoder: expert group has {n} tokens; need 1..{self.pos.shape[0]} (max_expert_tokens)"
            )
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
            self.streams[s] = nn.ModuleDict(
                {
                    "ln1": nn.LayerNorm(d, elementwise_affine=False),
                    "qkv": nn.Linear(d, 3 * d),
                    "out": nn.Linear(d, d),
                    "ln2": nn.LayerNorm(d, elementwise_affine=False),
                    "ff": _mlp(d, int(d * mlp_ratio), d, dropout),
                    "ada": ada,
                    "q_norm": nn.LayerNorm(d // n_heads),
                    "k_norm": nn.LayerNorm(d // n_heads),
                }
            )

    def forward(
        self, c: torch.Tensor, r: torch.Tensor, temb: torch.Tensor, c_mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``c (B, Lc, d)``, ``r (B, Lr, d)``, ``temb (B, d)``; ``c_mask (B, Lc)`` bool (True = real
        token) hides C's padding as keys (None: every token is real). Returns the new ``(c, r)``."""
        b, h = c.shape[0], self.n_heads
        mods, qs, ks, vs = {}, [], [], []
        for s, x in (("c", c), ("r", r)):
            p = self.streams[s]
            mods[s] = p["ada"](F.silu(temb)).chunk(6, -1)
            q, k, v = p["qkv"](_modulate(p["ln1"](x), mods[s][0], mods[s][1])).chunk(3, -1)
            q, k, v = (t.reshape(b, t.shape[1], h, -1).transpose(1, 2) for t in (q, k, v))
            qs.append(p["q_norm"](q))
            ks.append(p["k_norm"](k))
            vs.append(v)
        keep = None
        if c_mask is not None:  # (B, 1, 1, Lc + Lr): every query sees the real C tokens and all of R
            keep = torch.cat([c_mask.bool(), c_mask.new_ones(b, r.shape[1], dtype=torch.bool)], 1)[:, None, None]
        att = F.scaled_dot_product_attention(
            torch.cat(qs, 2),
            torch.cat(ks, 2),
            torch.cat(vs, 2),
            attn_mask=keep,
            dropout_p=self.dropout if self.training else 0.0,
        )
        att = att.transpose(1, 2).reshape(b, att.shape[2], -1)
        outs = []
        for s, x, a in (("c", c, att[:, : c.shape[1]]), ("r", r, att[:, c.shape[1] :])):
            p, m = self.streams[s], mods[s]
            x = x + m[2][:, None] * p["out"](a)
            x = x + m[5][:, None] * p["ff"](_modulate(p["ln2"](x), m[3], m[4]))
            outs.append(x)
        return outs[0], outs[1]
