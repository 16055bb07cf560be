"""HMEF settings: the expert and scene-source names, :class:`HMEFConfig` (architecture and diffusion
settings, with the ``tiny`` / ``full`` presets) and :class:`InputDims` (widths of the frozen inputs)."""

from __future__ import annotations

from dataclasses import dataclass

EXPERTS: tuple[str, ...] = ("sem", "geo", "dyn", "traj")
"""Expert groups, in the order used for α and per-expert outputs."""
SCENE_SOURCES: tuple[str, ...] = ("vlm", "jepa", "geo")
"""Scene-context sources: non-action VLM tokens, current-frame JEPA tokens, current-frame geometric tokens."""
PLANNERS: tuple[str, ...] = ("hmef", "ae", "ae-seq")
"""Planner heads on the frozen features: HMEF, or the ReCogDrive-style action expert (``HMEFConfig.planner``)."""
HISTORY_INPUTS: tuple[str, ...] = ("full", "none")
"""``HMEFConfig.history`` choices."""
AE_BRANCH = "ae"
AE_PLANNERS: tuple[str, ...] = ("ae", "ae-seq")
"""The action-expert heads (one branch, no expert features, no teachers)."""
"""The action expert's one branch name (where HMEF has one branch per expert)."""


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
    keeps the early poses' resolution (x spans ~0-10 m at 0.5 s but ~0-100 m at 4 s). Per-coordinate
    ranges (``--model.no-norm-per-step``) showed no resolved difference on val, so per step stays the
    default (docs/history_from_docstrings.md)."""
    norm_margin: float = 0.05
    """Ranges are widened by this fraction of their span on each side (headroom for test scenes)."""
    dropout: float = 0.0
    """Dropout in attention and feed-forward layers."""
    history: str = "full"
    """Ego history input of the HMEF head: ``full`` (the 4 past poses) or ``none`` (always zeros, at
    training and at inference: PlanTF's ``use_ego_history: false``). The frozen Stage 2 tokens are
    untouched: their prompt states the history and speed (``coworld_rl.models.vlm.text``)."""
    history_dropout: float = 0.0
    """Training only: probability per sample of zeroing the ego history input (0: off)."""
    state_dropout: float = 0.0
    """Training only (PlanTF's ``state_dropout``, 0.75 there): probability per sample, drawn
    independently for the velocity and for the acceleration input, of zeroing it, so the head cannot
    lean on the ego's current motion alone (0: off). The command is never dropped."""
    planner: str = "hmef"
    """``hmef``: the paper's hierarchical multi-expert fusion. ``ae``: the Table 5 baseline "VLM+AE",
    a ReCogDrive-style action expert: one pose stream conditioned on the VLM's hidden states as a
    plain token sequence (the non-action context and every expert token, one Perceiver with
    ``n_latents`` x 3 latents: the width of HMEF's C), with no
    expert branches, no per-step expert features, no α-fusion and no teacher tokens. It keeps the
    same denoiser blocks, ego MLPs, flow loss and sampler, so the table isolates the conditioning.
    ``ae-seq``: the same action expert without the compression, as ReCogDrive's DiT reads the VLM:
    C is the hidden-state sequence itself (one LayerNorm + Linear to ``d_model`` per token) and the
    joint attention masks its padding. ``experts`` and ``scene_sources`` are ignored by both."""

    def __post_init__(self) -> None:
        self.experts, self.scene_sources = tuple(self.experts), tuple(self.scene_sources)
        if self.d_model % self.n_heads:
            raise ValueError(f"HMEFConfig.d_model={self.d_model} must be divisible by n_heads={self.n_heads}")
        for name in (
            "d_model",
            "n_heads",
            "n_layers",
            "expert_layers",
            "perceiver_layers",
            "n_latents",
            "steps",
            "max_expert_tokens",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"HMEFConfig.{name} must be >= 1, got {getattr(self, name)}")
        bad = [e for e in self.experts if e not in EXPERTS]
        if bad or not self.experts or len(set(self.experts)) != len(self.experts):
            raise ValueError(f"HMEFConfig.experts={self.experts}: need distinct names from {EXPERTS}")
        bad = [s for s in self.scene_sources if s not in SCENE_SOURCES]
        if bad or len(set(self.scene_sources)) != len(self.scene_sources):
            raise ValueError(f"HMEFConfig.scene_sources={self.scene_sources}: need distinct names from {SCENE_SOURCES}")
        if self.planner not in PLANNERS:
            raise ValueError(f"HMEFConfig.planner must be one of {PLANNERS}, got {self.planner!r}")
        if self.chain not in ("shared", "per_expert"):
            raise ValueError(f"HMEFConfig.chain must be 'shared' or 'per_expert', got {self.chain!r}")
        if self.lambda_fusion < 0 or self.fusion_logit_scale <= 0 or self.tau_std <= 0 or self.norm_margin < 0:
            raise ValueError(
                "HMEFConfig: lambda_fusion >= 0, fusion_logit_scale > 0, tau_std > 0, norm_margin >= 0 required"
            )
        if not 0 <= self.dropout < 1:
            raise ValueError(f"HMEFConfig.dropout must be in [0, 1), got {self.dropout}")
        if self.history not in HISTORY_INPUTS:
            raise ValueError(f"HMEFConfig.history must be one of {HISTORY_INPUTS}, got {self.history!r}")
        for name in ("history_dropout", "state_dropout"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"HMEFConfig.{name} must be in [0, 1], got {getattr(self, name)}")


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
    # dropout 0.1 and fusion_logit_scale 10: neither alternative (dropout 0, scale 1) showed a resolved
    # difference on val, so they stay (docs/history_from_docstrings.md); dropout costs nothing in RL: sampling runs in
    # exact mode.
    return HMEFConfig(
        d_model=64,
        n_heads=4,
        n_layers=2,
        expert_layers=1,
        perceiver_layers=1,
        n_latents=4,
        mlp_ratio=2.0,
        fusion_logit_scale=10.0,
        dropout=0.1,
    )


def full() -> HMEFConfig:
    """The paper-scale action expert network (GPU)."""
    return HMEFConfig(d_model=512, n_heads=8, n_layers=8, expert_layers=2, perceiver_layers=2, n_latents=32)
