"""Closed-loop PPO pieces: a critic on the frozen features, GAE over env steps, and the loss.

DPPO's two-level MDP (``rl_diffusion_report.md`` §3, §10.3). Every env step t (0.5 s of driving)
holds an inner chain of K denoising steps k = 0..K−1 (noisiest first); the inner chain's only
reward is the env reward r_t, paid at its last step. The critic V(s_t) lives at the env level: on
the frozen features of the observation (the frozen VLM and teachers; never the actor's weights).

* Env level (torchrl's :class:`~torchrl.objectives.value.GAE`, ``gamma``, ``lmbda``)::

      δ_t = r_t + γ·(1 − terminated_t)·V(s_{t+1}) − V(s_t)
      A_t = δ_t + γ·λ·(1 − done_t)·A_{t+1},      value target R_t = A_t + V(s_t)

  A truncated episode (horizon, or the end of a collected batch) bootstraps from V(s_{t+1});
  only a terminal step (collision, off-road, route end) cuts it.
* Denoising level: the env-step advantage is spread over the K steps of the chain that produced
  a_t with the denoising discount γ_d (DPPO's ``gamma_denoising``; ChainGRPOLoss's
  ``gamma_denoise``)::

      Â_{t,k} = A_t · γ_d^{K−1−k}        (k = K−1, the step that emits a_t, gets A_t itself)

  i.e. the inner chain is discounted towards its noisier steps, whose effect on r_t is weakest.
  Each (t, k) pair is one PPO sample with its own ratio ρ_{t,k} = exp(log p_θ,k − log p_old,k).

:class:`ClosedLoopPPOLoss` is the open-loop :class:`~coworld_rl.rl.loss.ChainGRPOLoss` (clipped
per-step surrogate + exact KL to the frozen base) with G = 1 and the GAE advantage in place of
the group advantage, plus ``loss_value`` = c_v · ½·(V_φ(s_t) − R_t)² (optionally clipped around the
rollout's value, as PPO2), and optionally ``loss_dagger`` = c_D · L_act(features of s_t, expert plan of s_t):
HMEF's Stage 3 loss (diffusion + fusion, :meth:`HMEF.loss`) on the expert's plans of the states the
rollout visited (DAgger-style imitation; the open-loop loss's ``bc_coef`` term, on these labels
instead of a scene's logged future).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import nn
from torchrl.objectives import LossModule
from torchrl.objectives.value import GAE

from coworld_rl.models.hmef import EXPERTS, HMEFFeatures, InputDims
from coworld_rl.rl.loss import ChainGRPOLoss, imitation_loss
from coworld_rl.rl.policy import FlowSDEPolicy
from coworld_rl.types import H_HIST, POSE_DIM

_N_COMMANDS = 4


def _masked_mean(tok: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """(B, n, d) -> (B, d); zeros when n = 0 or every token is masked."""
    if tok.shape[1] == 0:
        return tok.new_zeros(tok.shape[0], tok.shape[-1])
    w = torch.ones(tok.shape[:2], device=tok.device) if mask is None else mask.float()
    return (tok.float() * w[..., None]).sum(1) / w.sum(1, keepdim=True).clamp_min(1.0)


def pooled_features(feats: HMEFFeatures) -> torch.Tensor:
    """The critic's input: every frozen token group mean-pooled, plus the ego state.

    ``(B, 5·d_vlm + d_jepa + d_geo + 3H + 8)``: sem, geo, dyn, traj, ctx (masked) | jepa | geo_scene |
    history/30, velocity/20, acceleration/3, one-hot command (the scales HMEF uses).
    """
    parts = [_masked_mean(getattr(feats, e)) for e in EXPERTS]
    parts += [_masked_mean(feats.ctx, feats.ctx_mask), _masked_mean(feats.jepa), _masked_mean(feats.geo_scene)]
    parts += [
        feats.history.float().flatten(1) / 30.0,
        feats.velocity.float() / 20.0,
        feats.acceleration.float() / 3.0,
        nn.functional.one_hot(feats.command.long().clamp(0, _N_COMMANDS - 1), _N_COMMANDS).float(),
    ]
    return torch.cat(parts, -1)


def critic_input_dim(dims: InputDims) -> int:
    return 5 * dims.d_vlm + dims.d_jepa + dims.d_geo + H_HIST * POSE_DIM + 2 + 2 + _N_COMMANDS


class ValueHead(nn.Module):
    """V(s): LayerNorm + MLP on :func:`pooled_features` of the frozen features -> ``(B,)``."""

    def __init__(self, dims: InputDims, hidden: int = 128, layers: int = 2):
        super().__init__()
        d_in = critic_input_dim(dims)
        mods: list[nn.Module] = [nn.LayerNorm(d_in)]
        for i in range(layers):
            mods += [nn.Linear(d_in if i == 0 else hidden, hidden), nn.Tanh()]
        mods.append(nn.Linear(hidden if layers else d_in, 1))
        self.net = nn.Sequential(*mods)

    def forward(self, feats: HMEFFeatures) -> torch.Tensor:
        return self.net(pooled_features(feats)).squeeze(-1)


def env_step_gae(td: TensorDict, gamma: float, lmbda: float) -> TensorDict:
    """Fill ``advantage`` and ``value_target`` (shape ``[*batch, 1]``) of a rollout ``td`` of shape
    ``[..., T]`` (time last) that already holds ``state_value`` and ``("next", "state_value")``
    (``[..., T, 1]``), ``("next", "reward" | "done" | "terminated")``. torchrl's GAE, no value net."""
    return GAE(gamma=gamma, lmbda=lmbda, value_network=None, average_gae=False)(td)


class ClosedLoopPPOLoss(LossModule):
    """Clipped chain loss + KL to the frozen base (the open-loop loss, G = 1) + the critic's loss.

    Input TensorDict (batch size ``[N]`` env steps): ``chain (N, K+1, T, D)`` normalised,
    ``action_log_prob (N, K)`` of the behaviour policy, ``advantage (N,)`` (already normalised if
    wanted), ``value_target (N,)``, ``state_value (N,)`` (the rollout's critic value) and
    ``features`` (the HMEFFeatures tensors of s_t).

    With ``dagger_coef`` > 0 it also reads ``expert_plan (N, T, 3)`` (metres, ego frame of s_t).

    Returns ``loss_policy``, ``loss_kl`` (if kl_coef > 0), ``loss_value``, ``loss_dagger`` (if
    dagger_coef > 0) and diagnostics (ChainGRPOLoss's ``approx_kl``, ``clip_fraction``, ``ratio_*``,
    ``kl_base``; ``explained_variance``, ``value_mean``; ``dagger_bc``, the unweighted Stage 3 loss on
    the expert plans, and ``dagger_fused_mse``, its fused prediction's normalised MSE).
    ``train_steps`` K′ > 0 trains only the last K′ steps (the DAgger term trains the whole model, as Stage 3).
    """

    def __init__(
        self,
        policy: FlowSDEPolicy,
        critic: ValueHead,
        clip_epsilon: float = 0.2,
        kl_coef: float = 0.01,
        gamma_denoise: float = 0.8,
        vf_coef: float = 0.5,
        value_clip: float = 0.0,
        train_steps: int = 0,
        dagger_coef: float = 0.0,
    ):
        super().__init__()
        self.chain_loss = ChainGRPOLoss(
            policy,
            clip_epsilon=clip_epsilon,
            kl_coef=kl_coef,
            bc_coef=0.0,
            gamma_denoise=gamma_denoise,
            train_steps=train_steps,
        )
        self.critic = critic
        self.vf_coef, self.value_clip, self.dagger_coef = vf_coef, value_clip, dagger_coef

    def forward(self, td: TensorDict) -> TensorDict:
        out = dict(self.chain_loss(td.select("chain", "action_log_prob", "advantage", "features")).items())
        if self.dagger_coef > 0:
            out.update(self.dagger_terms(td))
        out.update(self.value_terms(td))
        return TensorDict(out, batch_size=[])

    def dagger_terms(self, td: TensorDict) -> dict[str, torch.Tensor]:
        """``loss_dagger`` = c_D · (L_diff + L_fusion) of the actor on (features of s_t, expert plan of s_t).
        The features are frozen tensors, so the gradient reaches the actor's weights only."""
        if "expert_plan" not in td.keys():
            raise KeyError("ClosedLoopPPOLoss: dagger_coef > 0 needs td['expert_plan'] (the expert's plan of each s_t)")
        labelled = torch.isfinite(td["expert_plan"]).flatten(1).all(1)  # the env's label_every leaves NaN rows
        if not labelled.all():
            if not labelled.any():
                zero = td["expert_plan"].new_zeros(())
                return {"loss_dagger": zero, "dagger_bc": zero, "dagger_fused_mse": zero}
            td = td[labelled]
        feats = HMEFFeatures.from_tensors(dict(td["features"].items()))
        raw, bc = imitation_loss(self.chain_loss.policy.actor, feats, td["expert_plan"])
        return {"loss_dagger": self.dagger_coef * raw, "dagger_bc": raw.detach(), "dagger_fused_mse": bc["fused_mse"]}

    def value_terms(self, td: TensorDict) -> dict[str, torch.Tensor]:
        """``loss_value`` and the critic diagnostics alone (the critic-warm-up iterations)."""
        out = {}
        feats = HMEFFeatures.from_tensors(dict(td["features"].items()))
        v = self.critic(feats)
        target, v_old = td["value_target"], td["state_value"]
        err = (v - target) ** 2
        if self.value_clip > 0:  # PPO2: do not let one epoch move V far from the rollout's value
            v_clip = v_old + (v - v_old).clamp(-self.value_clip, self.value_clip)
            err = torch.maximum(err, (v_clip - target) ** 2)
        out["loss_value"] = self.vf_coef * 0.5 * err.mean()
        with torch.no_grad():
            var = target.var(unbiased=False)
            out["explained_variance"] = 1 - (target - v).var(unbiased=False) / var.clamp_min(1e-8)
            out["value_mean"] = v.mean()
        return out


__all__ = ["ClosedLoopPPOLoss", "ValueHead", "critic_input_dim", "env_step_gae", "pooled_features"]
