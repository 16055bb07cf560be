"""Group-relative advantages and the clipped per-step chain loss (GRPO over the denoising chain).

Open-loop RL (NAVSIM-style) is one decision per scene: G chains are sampled per scene, scored,
and the group mean is the baseline (``rl_diffusion_report.md`` §10.3). Each of the K denoising
steps is an action with its own importance ratio ρ_k = exp(log p_k − log p_k^old), and the
advantage is discounted towards the early (noisier) steps: Â_{ik} = A_i · γ^{K−1−k} (DDV2).

:class:`ChainGRPOLoss` is a TorchRL ``LossModule``: it reads a TensorDict and returns one with
``loss_policy``, ``loss_kl``, ``loss_bc`` and diagnostics (``approx_kl``, ``clip_fraction``,
``ratio_*``). The trainer sums the ``loss_*`` entries.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from coworld_rl.models.hmef import HMEFFeatures
from coworld_rl.rl.policy import FlowSDEPolicy, _unique_first, encode_rows, exact_mode


def group_advantages(
    rewards: torch.Tensor, std_floor: float = 0.05, clip: float = 5.0, global_std: bool = False
) -> tuple[torch.Tensor, torch.Tensor]:
    """GRPO advantages for ``rewards (B, G)``: (r − mean_g) / max(std, floor), clipped to ±clip.

    Returns ``(advantages (B, G), keep (B,) bool)``; ``keep`` is False for groups whose rewards are
    all equal (no learning signal; Flow-GRPO drops them). ``global_std`` divides by the std over
    the whole batch instead of the group's (Flow-GRPO's ``global_std=True``).
    """
    if rewards.ndim != 2:
        raise ValueError(f"group_advantages: rewards must be (B, G), got {tuple(rewards.shape)}")
    centred = rewards - rewards.mean(1, keepdim=True)
    std = (
        rewards.std(1, keepdim=True, unbiased=False)
        if not global_std
        else rewards.std(unbiased=False).expand(rewards.shape[0], 1)
    )
    adv = (centred / std.clamp_min(std_floor)).clamp(-clip, clip)
    keep = rewards.std(1, unbiased=False) > 1e-9
    return adv * keep[:, None], keep


def step_discount(steps: int, gamma: float, device=None) -> torch.Tensor:
    """(K,) γ^{K−1−k}: the last (cleanest) denoising step gets weight 1."""
    return gamma ** torch.arange(steps - 1, -1, -1, dtype=torch.float32, device=device)


def imitation_loss(actor, feats, target: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """HMEF's Stage 3 loss L_diff + L_fusion of ``actor`` on ``target`` plans ``(N, T, 3)`` (metres, ego
    frame), with dropout off (:func:`exact_mode`); returns ``(L, the loss dict)``. The open-loop BC
    term (the logged future) and the closed-loop DAgger term (the expert's plans) both use it."""
    with exact_mode(actor):
        parts = actor.loss(feats, target)
    return parts["loss_diff"] + parts["loss_fusion"], parts


class ChainGRPOLoss(LossModule):
    """Clipped surrogate over denoising steps + KL to the frozen base + optional BC.

    Input TensorDict, either layout:

    * flat rows ``[N]`` (the collector / replay-buffer path): ``chain (N, K+1, T, D)``,
      ``action_log_prob (N, K)``, ``advantage (N,)``, ``features`` ``[N]`` (HMEFFeatures tensors),
      optional ``scene_index (N,)`` (rows of one scene are encoded once) and ``future (N, T, 3)``
      (needed when ``bc_coef > 0``);
    * grouped ``[B]``: ``chain (B, G, K+1, T, D)``, ``sample_log_prob (B, G, K)``, ``advantage (B, G)``,
      ``features`` ``[B]``, ``future (B, T, 3)``.

    ``train_steps`` K′ > 0 trains only the last K′ denoising steps (DPPO); only those are recomputed.

    * ``loss_policy`` = −mean_{rows,k} min(ρ·Â, clip(ρ, 1±ε)·Â), Â_k = A·γ^{K−1−k}
    * ``loss_kl`` = β · mean_rows Σ_k ‖μ_θ − μ_base‖² / (2·std_k²) — the exact KL between the two
      Gaussian steps (same std), summed over the trained steps and dims.
    * ``loss_bc`` = λ_BC · the Stage 3 loss on the ground truth (keeps the planner near the data).

    Diagnostics: ``approx_kl`` (k3), ``clip_fraction``, ``ratio_mean/min/max``, ``ratio_dev_max``
    and ``ratio_dev_mean`` (|ρ − 1|; exactly 0 on an iteration's first minibatch), ``kl_base``.
    """

    def __init__(
        self,
        policy: FlowSDEPolicy,
        clip_epsilon: float = 0.2,
        kl_coef: float = 0.01,
        bc_coef: float = 0.1,
        gamma_denoise: float = 0.8,
        train_steps: int = 0,
    ):
        super().__init__()
        self.policy = policy
        self.clip_epsilon, self.kl_coef, self.bc_coef, self.gamma_denoise = (
            clip_epsilon,
            kl_coef,
            bc_coef,
            gamma_denoise,
        )
        self.train_steps = train_steps

    @staticmethod
    def _rows(td: TensorDict):
        """-> make_cond(model) (N rows), chain (N, K+1, T, D), old log p (N, K), advantage (N,),
        and the features / future once per scene (for BC)."""
        feats = HMEFFeatures.from_tensors(dict(td["features"].items()))
        future = td.get("future", None)
        old = td.get("action_log_prob", None)
        old = td["sample_log_prob"] if old is None else old
        chain = td["chain"]
        if chain.ndim == 5:  # grouped [B]
            b, g = chain.shape[:2]

            def make_cond(model):
                with exact_mode(model):
                    return model.encode_condition(feats).repeat_interleave(g)

            return (
                make_cond,
                chain.reshape(b * g, *chain.shape[2:]),
                old.reshape(b * g, -1),
                td["advantage"].reshape(-1),
                feats,
                future,
            )
        idx = td.get("scene_index", None)

        def make_cond(model):
            return encode_rows(model, feats, idx)

        if idx is not None:  # BC once per scene
            _, first, _ = _unique_first(idx.reshape(-1))
            return (
                make_cond,
                chain,
                old,
                td["advantage"].reshape(-1),
                feats.index(first),
                (future[first] if future is not None else None),
            )
        return make_cond, chain, old, td["advantage"].reshape(-1), feats, future

    def forward(self, td: TensorDict) -> TensorDict:
        make_cond, chain, old_lp, adv, feats, future = self._rows(td)
        cond = make_cond(self.policy.actor)
        k_all = old_lp.shape[-1]
        kp = self.train_steps if 0 < self.train_steps < k_all else k_all
        steps = torch.arange(k_all - kp, k_all)
        lp, means = self.policy.log_prob_rows(cond, chain, steps=steps, return_means=True)
        log_ratio = lp - old_lp[:, steps].to(lp.dtype)
        ratio = log_ratio.exp()
        a = adv[:, None].to(lp.dtype) * step_discount(k_all, self.gamma_denoise, adv.device)[steps].to(lp.dtype)
        surrogate = torch.minimum(ratio * a, ratio.clamp(1 - self.clip_epsilon, 1 + self.clip_epsilon) * a)
        out = {"loss_policy": -surrogate.mean()}
        if self.kl_coef > 0:
            base = self.policy.base
            with torch.no_grad():
                _, base_means = self.policy.log_prob_rows(
                    make_cond(base), chain, model=base, steps=steps, return_means=True
                )
            var = self.policy.step_std_dev().to(lp.dtype)[steps].pow(2)[None, :, None, None]
            kl = ((means - base_means) ** 2 / (2 * var)).sum((-3, -2, -1))
            out["loss_kl"] = self.kl_coef * kl.mean()
            out["kl_base"] = kl.mean().detach()
        if self.bc_coef > 0:
            if future is None:
                raise KeyError("ChainGRPOLoss: bc_coef > 0 needs td['future'] (the ground-truth plan)")
            out["loss_bc"] = self.bc_coef * imitation_loss(self.policy.actor, feats, future)[0]
        with torch.no_grad():
            dev = (ratio - 1).abs()
            out["approx_kl"] = ((ratio - 1) - log_ratio).mean()  # k3 estimator, >= 0
            out["clip_fraction"] = (dev > self.clip_epsilon).float().mean()
            out["ratio_mean"], out["ratio_min"], out["ratio_max"] = ratio.mean(), ratio.min(), ratio.max()
            out["ratio_dev_max"], out["ratio_dev_mean"] = dev.max(), dev.mean()
        return TensorDict(out, batch_size=[])
