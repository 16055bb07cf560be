"""Group-relative advantages and the clipped per-step chain loss (GRPO over the denoising chain).

Open-loop RL (NAVSIM-style) is one decision per scene: G chains are sampled per scene, scored,
and the group mean is the baseline (``rl_diffusion_report.md`` §10.3). Each of the K denoising
steps is an action with its own importance ratio ρ_k = exp(log p_k − log p_k^old), and the
advantage is discounted towards the early (noisier) steps: Â_{ik} = A_i · γ^{K−1−k} (DDV2).

:class:`ChainGRPOLoss` is a TorchRL ``LossModule``: it reads a TensorDict and returns one with
``loss_policy``, ``loss_kl``, ``loss_bc`` and diagnostics (``approx_kl``, ``clip_fraction``,
``ratio_mean``, ``ratio_max``). The trainer sums the ``loss_*`` entries.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from coworld_rl.models.hmef import HMEFFeatures
from coworld_rl.rl.policy import FlowSDEPolicy


def group_advantages(rewards: torch.Tensor, std_floor: float = 0.05, clip: float = 5.0,
                     global_std: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """GRPO advantages for ``rewards (B, G)``: (r − mean_g) / max(std, floor), clipped to ±clip.

    Returns ``(advantages (B, G), keep (B,) bool)``; ``keep`` is False for groups whose rewards are
    all equal (no learning signal; Flow-GRPO drops them). ``global_std`` divides by the std over
    the whole batch instead of the group's (Flow-GRPO's ``global_std=True``).
    """
    if rewards.ndim != 2:
        raise ValueError(f"group_advantages: rewards must be (B, G), got {tuple(rewards.shape)}")
    centred = rewards - rewards.mean(1, keepdim=True)
    std = rewards.std(1, keepdim=True, unbiased=False) if not global_std else rewards.std(unbiased=False).expand(rewards.shape[0], 1)
    adv = (centred / std.clamp_min(std_floor)).clamp(-clip, clip)
    keep = rewards.std(1, unbiased=False) > 1e-9
    return adv * keep[:, None], keep


def step_discount(steps: int, gamma: float, device=None) -> torch.Tensor:
    """(K,) γ^{K−1−k}: the last (cleanest) denoising step gets weight 1."""
    return gamma ** torch.arange(steps - 1, -1, -1, dtype=torch.float32, device=device)


class ChainGRPOLoss(LossModule):
    """Clipped surrogate over denoising steps + KL to the frozen base + optional BC.

    Input TensorDict (batch size ``[B]``): ``chain (B, G, K+1, T, D)``, ``sample_log_prob (B, G, K)``,
    ``advantage (B, G)``, ``future (B, T, 3)`` (for BC) and ``features`` (the HMEFFeatures tensors).

    * ``loss_policy`` = −mean_{b,g,k} min(ρ·Â, clip(ρ, 1±ε)·Â)
    * ``loss_kl`` = β · mean_{b,g} Σ_k ‖μ_θ − μ_base‖² / (2·std_k²) — the exact KL between the two
      Gaussian steps (same std), summed over steps and dims.
    * ``loss_bc`` = λ_BC · the Stage 3 loss on the ground truth (keeps the planner near the data).
    """

    def __init__(self, policy: FlowSDEPolicy, clip_epsilon: float = 0.2, kl_coef: float = 0.01,
                 bc_coef: float = 0.1, gamma_denoise: float = 0.8):
        super().__init__()
        self.policy = policy
        self.clip_epsilon, self.kl_coef, self.bc_coef, self.gamma_denoise = clip_epsilon, kl_coef, bc_coef, gamma_denoise

    def forward(self, td: TensorDict) -> TensorDict:
        feats = HMEFFeatures.from_tensors(dict(td["features"].items()))
        chain, old_lp, adv = td["chain"], td["sample_log_prob"], td["advantage"]
        need_kl = self.kl_coef > 0
        lp, means = self.policy.log_prob(feats, chain, return_means=True)
        k = lp.shape[-1]
        log_ratio = lp - old_lp
        ratio = log_ratio.exp()
        a = adv[..., None] * step_discount(k, self.gamma_denoise, adv.device)
        surrogate = torch.minimum(ratio * a, ratio.clamp(1 - self.clip_epsilon, 1 + self.clip_epsilon) * a)
        out = {"loss_policy": -surrogate.mean()}
        if need_kl:
            with torch.no_grad():
                _, base_means = self.policy.log_prob(feats, chain, model=self.policy.base, return_means=True)
            var = self.policy.step_std_dev().pow(2)[None, None, :, None, None]
            kl = ((means - base_means) ** 2 / (2 * var)).sum((-3, -2, -1))
            out["loss_kl"] = self.kl_coef * kl.mean()
            out["kl_base"] = kl.mean().detach()
        if self.bc_coef > 0:
            bc = self.policy.actor.loss(feats, td["future"])
            out["loss_bc"] = self.bc_coef * (bc["loss_diff"] + bc["loss_fusion"])
        with torch.no_grad():
            out["approx_kl"] = ((ratio - 1) - log_ratio).mean()  # k3 estimator, >= 0
            out["clip_fraction"] = ((ratio - 1).abs() > self.clip_epsilon).float().mean()
            out["ratio_mean"] = ratio.mean()
            out["ratio_max"] = ratio.max()
        return TensorDict(out, batch_size=[])
