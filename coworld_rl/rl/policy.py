"""The HMEF denoising chain as a stochastic policy with an exact log-likelihood (DESIGN §5).

The deterministic Euler ODE of Stage 3 becomes the Flow-GRPO SDE (``rl_diffusion_report.md`` §4.1,
§10.2). In the σ convention (σ = 1 − τ: σ = 1 is noise, σ = 0 is data; x_σ = (1−σ)·x0 + σ·ε) each
of the K steps σ_k → σ_{k+1} (Δ_k = σ_{k+1} − σ_k < 0) is a Gaussian::

    x̂0   = fused clean prediction of the model at (x_k, τ_k)
    v    = ε̂ − x̂0,  ε̂ = (x_k − (1−σ_k)·x̂0) / σ_k
    s_k  = a · sqrt(σ_k / (1 − σ_k))            (σ_k = 1 replaced by σ_1 in the denominator)
    μ_k  = x_k·(1 + s_k²Δ_k/(2σ_k)) + v·(1 + s_k²(1−σ_k)/(2σ_k))·Δ_k
    x_{k+1} ~ N(μ_k, s_k²·|Δ_k|)

The noise schedule s_k is fixed (it does not depend on θ), the same in sampling and scoring, and
nothing sampled is clipped, so ``log_prob(chain)`` recomputes exactly the numbers that
:meth:`FlowSDEPolicy.sample` returned. log p_k is summed over the T·D = 24 action dims (fp32).
``a = 0`` gives back the deterministic ODE, which evaluation uses.

Shapes: ``B`` scenes, ``G`` samples per scene, ``K`` steps, ``T`` = 8 poses, ``D`` = 3.
Chains are in HMEF's normalised action space; trajectories are denormalised (metres, rad).

The policy keeps a frozen copy of the supervised HMEF beside the fine-tuned one (DPPO): the KL
term and the "w/o RL" rows read the frozen base.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from coworld_rl.models.hmef import HMEF, HMEFFeatures, HMEFPlanner, scene_noise


@dataclass
class SDEConfig:
    """The stochastic sampler over HMEF's denoising chain."""

    steps: int = 10
    """K denoising steps (the Stage 3 default)."""
    noise_level: float = 0.3
    """Flow-GRPO's ``a``: per-step std s_k = a·sqrt(σ/(1−σ)). 0 is the deterministic ODE."""

    def __post_init__(self) -> None:
        if self.steps < 1:
            raise ValueError(f"SDEConfig.steps must be >= 1, got {self.steps}")
        if self.noise_level < 0:
            raise ValueError(f"SDEConfig.noise_level must be >= 0, got {self.noise_level}")


def sigma_grid(steps: int, device=None) -> torch.Tensor:
    """(K+1,) σ_0 = 1 > σ_1 > … > σ_K = 0, the σ view of HMEF's uniform τ grid."""
    return torch.linspace(1.0, 0.0, steps + 1, device=device)


def step_std(sigmas: torch.Tensor, noise_level: float) -> torch.Tensor:
    """(K,) s_k = a·sqrt(σ_k / (1 − σ_k)), with σ_0 = 1 replaced by σ_1 in the denominator."""
    s = sigmas[:-1]
    den = torch.where(s >= 1.0, sigmas[1].expand_as(s), s)
    return noise_level * torch.sqrt(s / (1.0 - den))


def sde_mean(x: torch.Tensor, x0: torch.Tensor, sigma: float | torch.Tensor, sigma_next: float | torch.Tensor,
             s: float | torch.Tensor) -> torch.Tensor:
    """μ of one Flow-GRPO step from x_σ and the clean prediction x̂0 (any matching shapes)."""
    eps = (x - (1.0 - sigma) * x0) / sigma
    v = eps - x0
    delta = sigma_next - sigma
    return x * (1.0 + s**2 * delta / (2.0 * sigma)) + v * (1.0 + s**2 * (1.0 - sigma) / (2.0 * sigma)) * delta


def gaussian_log_prob(x: torch.Tensor, mean: torch.Tensor, std: float | torch.Tensor) -> torch.Tensor:
    """log N(x; mean, std²) summed over the last two dims (T, D)."""
    std = torch.as_tensor(std, dtype=x.dtype, device=x.device)
    lp = -((x - mean) ** 2) / (2 * std**2) - torch.log(std) - 0.5 * math.log(2 * math.pi)
    return lp.sum((-2, -1))


class FlowSDEPolicy(nn.Module):
    """Fine-tuned HMEF (``actor``) beside its frozen supervised copy (``base``).

    ``planner`` supplies the frozen VLM and teachers (features) and the deterministic evaluation
    path; its ``hmef`` *is* the actor, so ``planner.plan`` plans with the fine-tuned weights.
    """

    def __init__(self, planner: HMEFPlanner, cfg: SDEConfig | None = None):
        super().__init__()
        if planner.hmef.cfg.chain != "shared":
            raise ValueError("FlowSDEPolicy needs HMEF's shared chain (HMEFConfig.chain='shared'); "
                             f"this checkpoint uses {planner.hmef.cfg.chain!r}")
        self.cfg = cfg or SDEConfig(steps=planner.steps)
        self.planner = planner
        self.actor: HMEF = planner.hmef
        self.base: HMEF = copy.deepcopy(planner.hmef).eval().requires_grad_(False)
        sig = sigma_grid(self.cfg.steps)
        self.register_buffer("sigmas", sig, persistent=False)
        self.register_buffer("stds", step_std(sig, self.cfg.noise_level), persistent=False)

    @property
    def steps(self) -> int:
        return self.cfg.steps

    def step_means(self, model: HMEF, cond, chain: torch.Tensor) -> torch.Tensor:
        """μ_k for every step of stored chains: ``chain (N, K+1, T, D)`` -> ``(N, K, T, D)``."""
        n, k1 = chain.shape[:2]
        means = []
        for k in range(k1 - 1):
            sig, sig_next = self.sigmas[k], self.sigmas[k + 1]
            x0 = model.denoise_step(chain[:, k], 1.0 - sig, cond).x0_fused
            means.append(sde_mean(chain[:, k], x0, sig, sig_next, self.stds[k]))
        return torch.stack(means, 1)

    def step_std_dev(self) -> torch.Tensor:
        """(K,) per-step transition std s_k·sqrt(|Δ_k|) in normalised units."""
        return self.stds * torch.sqrt(self.sigmas[:-1] - self.sigmas[1:])

    @torch.no_grad()
    def sample(self, feats: HMEFFeatures, group: int, generator: torch.Generator | None = None,
               model: HMEF | None = None):
        """G SDE samples per scene.

        Returns ``trajectories (B, G, T, 3)`` (metres, ego frame), ``chain (B, G, K+1, T, D)``
        (normalised) and ``log_prob (B, G, K)``.
        """
        model = model or self.actor
        cond = model.encode_condition(feats).repeat_interleave(group)
        n = cond.batch_size
        shape = (n, model.horizon, 3)
        x = torch.randn(shape, generator=generator).to(self.sigmas.device)
        chain, lps = [x], []
        std_dev = self.step_std_dev()
        for k in range(self.steps):
            sig, sig_next = self.sigmas[k], self.sigmas[k + 1]
            x0 = model.denoise_step(x, 1.0 - sig, cond).x0_fused
            mu = sde_mean(x, x0, sig, sig_next, self.stds[k])
            if float(std_dev[k]) > 0:
                x = mu + std_dev[k] * torch.randn(shape, generator=generator).to(mu.device)
                lps.append(gaussian_log_prob(x, mu, std_dev[k]))
            else:
                x = mu
                lps.append(torch.zeros(n, device=mu.device))
            chain.append(x)
        b = n // group
        traj = model.normalizer.denormalize(x).reshape(b, group, model.horizon, 3)
        return traj, torch.stack(chain, 1).reshape(b, group, self.steps + 1, model.horizon, 3), \
            torch.stack(lps, 1).reshape(b, group, self.steps)

    def log_prob(self, feats: HMEFFeatures, chain: torch.Tensor, model: HMEF | None = None,
                 return_means: bool = False):
        """Recompute ``log_prob (B, G, K)`` of stored chains ``(B, G, K+1, T, D)`` under ``model``
        (default the actor; gradients flow). With ``return_means`` also returns μ ``(B, G, K, T, D)``."""
        model = model or self.actor
        b, g = chain.shape[:2]
        cond = model.encode_condition(feats).repeat_interleave(g)
        flat = chain.reshape(b * g, *chain.shape[2:])
        means = self.step_means(model, cond, flat)
        std_dev = self.step_std_dev()
        lp = torch.stack([gaussian_log_prob(flat[:, k + 1], means[:, k], std_dev[k]) for k in range(self.steps)], 1)
        lp = lp.reshape(b, g, self.steps)
        if return_means:
            return lp, means.reshape(b, g, *means.shape[1:])
        return lp


def load_planner(path: Path | str, device: str = "cpu") -> HMEFPlanner:
    """Registry entry for stage "rl": the Stage 3 planner named by ``meta.json``'s parent, with
    the fine-tuned HMEF weights of this checkpoint."""
    from coworld_rl.checkpoint import CheckpointError, load_checkpoint
    from coworld_rl.models.hmef import load_planner as load_stage3

    ckpt = load_checkpoint(path, stage="rl")
    parent = ckpt.meta.get("parent")
    if not parent or not Path(parent).exists():
        raise CheckpointError(f"{ckpt.path / 'meta.json'}: field 'parent' (the Stage 3 checkpoint) is {parent!r}, which does not exist")
    planner = load_stage3(parent, device)
    state = {k[len("actor."):]: v for k, v in ckpt.state_dict.items() if k.startswith("actor.")}
    missing, unexpected = planner.hmef.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{ckpt.path / 'model.safetensors'}: weights do not fit the parent HMEF "
                              f"(missing {missing[:5]}, unexpected {unexpected[:5]})")
    planner.hmef.eval()
    return planner


__all__ = ["FlowSDEPolicy", "SDEConfig", "gaussian_log_prob", "load_planner", "scene_noise", "sde_mean", "sigma_grid", "step_std"]
