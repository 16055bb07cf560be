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

**Exact ratios.** Sampling and log-prob recomputation must evaluate *the same function*, or the
first PPO ratio is not 1 (dropout in train mode alone gives ratios far from 1 before any update).
Every network evaluation here runs under :func:`exact_mode`: dropout off (eval mode) and PyTorch's
MHA / TransformerEncoder inference fast path off (it is taken only under no_grad, so it would make
the no-grad sampling differ from the with-grad recomputation by ~3e-5 in log p).
Rows are independent, so a minibatch recomputes bit-identical log-probs (tested). The network
also runs in float64 after ``policy.double()``.

TorchRL: :class:`ChainActor` wraps the policy as a ``TensorDictModule`` for collectors (flat rows
``[N]`` of scene features in, ``action (N, T, 3)``, ``action_log_prob (N, K)`` and
``chain (N, K+1, T, D)`` out). Stable API (h4b's closed-loop PPO reuses it):
``FlowSDEPolicy.sample / log_prob`` (grouped ``(B, G, …)``), ``sample_rows / log_prob_rows``
(flat rows with a per-row condition), ``encode_rows`` and :class:`ChainActor`.
"""

from __future__ import annotations

import contextlib
import copy
import math
from dataclasses import dataclass, fields
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from coworld_rl.checkpoint import (
    CheckpointError,
    find_checkpoint,
    load_checkpoint,
    locate_recorded,
    recorded_parent_shas,
)
from coworld_rl.models.hmef import HMEF, Condition, HMEFFeatures, HMEFPlanner, scene_noise
from coworld_rl.models.hmef import load_planner as load_stage3

FEATURE_KEYS: tuple[str, ...] = tuple(f.name for f in fields(HMEFFeatures))
"""Names of the :class:`HMEFFeatures` tensors, as stored under ``td["features"]``."""


@contextlib.contextmanager
def exact_mode(*models: nn.Module):
    """Evaluate ``models`` as one fixed function: eval mode (no dropout) and no MHA fast path.

    Restores the previous training flags and fast-path setting on exit.
    """
    flags = [m.training for m in models]
    fast = torch.backends.mha.get_fastpath_enabled()
    torch.backends.mha.set_fastpath_enabled(False)
    for m in models:
        m.eval()
    try:
        yield
    finally:
        torch.backends.mha.set_fastpath_enabled(fast)
        for m, f in zip(models, flags):
            m.train(f)


def encode_rows(model: HMEF, feats: HMEFFeatures, scene_index: torch.Tensor | None = None) -> Condition:
    """Condition for ``N`` rows; rows with the same ``scene_index (N,)`` share one encoding (the G
    samples of a scene are encoded once, then indexed). Runs under :func:`exact_mode`: build every
    condition that :meth:`FlowSDEPolicy.log_prob_rows` reads with this function."""
    with exact_mode(model):
        if scene_index is None:
            return model.encode_condition(feats)
        _, first, inverse = _unique_first(scene_index.reshape(-1))
        return model.encode_condition(feats.index(first)).index(inverse)


def _unique_first(idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(unique values, first row of each, inverse (N,))``."""
    uniq, inverse = torch.unique(idx, return_inverse=True)
    first = torch.full((len(uniq),), len(idx), dtype=torch.long, device=idx.device)
    first.scatter_reduce_(0, inverse, torch.arange(len(idx), device=idx.device), "amin")
    return uniq, first, inverse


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


def sde_mean(
    x: torch.Tensor,
    x0: torch.Tensor,
    sigma: float | torch.Tensor,
    sigma_next: float | torch.Tensor,
    s: float | torch.Tensor,
) -> torch.Tensor:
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
            raise ValueError(
                "FlowSDEPolicy needs HMEF's shared chain (HMEFConfig.chain='shared'); "
                f"this checkpoint uses {planner.hmef.cfg.chain!r}"
            )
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
    def sample_rows(self, cond: Condition, generator: torch.Generator | None = None, model: HMEF | None = None):
        """One SDE chain per row of ``cond`` (N rows).

        Returns ``trajectories (N, T, 3)`` (metres, ego frame), ``chain (N, K+1, T, D)``
        (normalised) and ``log_prob (N, K)``, all in the model's dtype.
        """
        model = model or self.actor
        n, dt = cond.batch_size, model.dtype
        shape = (n, model.horizon, 3)
        dev = self.sigmas.device
        x = torch.randn(shape, generator=generator, dtype=dt).to(dev)
        chain, lps = [x], []
        sig_all, stds, std_dev = self.sigmas.to(dt), self.stds.to(dt), self.step_std_dev().to(dt)
        with exact_mode(model):
            for k in range(self.steps):
                sig, sig_next = sig_all[k], sig_all[k + 1]
                x0 = model.denoise_step(x, 1.0 - sig, cond).x0_fused
                mu = sde_mean(x, x0, sig, sig_next, stds[k])
                if float(std_dev[k]) > 0:
                    x = mu + std_dev[k] * torch.randn(shape, generator=generator, dtype=dt).to(dev)
                    lps.append(gaussian_log_prob(x, mu, std_dev[k]))
                else:
                    x = mu
                    lps.append(torch.zeros(n, device=dev, dtype=dt))
                chain.append(x)
        return model.normalizer.denormalize(x), torch.stack(chain, 1), torch.stack(lps, 1)

    def log_prob_rows(
        self,
        cond: Condition,
        chain: torch.Tensor,
        model: HMEF | None = None,
        steps: torch.Tensor | None = None,
        return_means: bool = False,
    ):
        """Recompute ``log_prob (N, K')`` of stored chains ``(N, K+1, T, D)`` under ``model`` (default
        the actor; gradients flow). ``steps``: the step indices to score (default all K, in order);
        only those steps are evaluated. With ``return_means`` also returns μ ``(N, K', T, D)``."""
        model = model or self.actor
        dt = model.dtype
        ks = torch.arange(self.steps) if steps is None else torch.as_tensor(steps)
        chain = chain.to(dt)
        sig_all, stds, std_dev = self.sigmas.to(dt), self.stds.to(dt), self.step_std_dev().to(dt)
        means, lps = [], []
        with exact_mode(model):
            for k in ks.tolist():
                x0 = model.denoise_step(chain[:, k], 1.0 - sig_all[k], cond).x0_fused
                mu = sde_mean(chain[:, k], x0, sig_all[k], sig_all[k + 1], stds[k])
                means.append(mu)
                lps.append(
                    gaussian_log_prob(chain[:, k + 1], mu, std_dev[k])
                    if float(std_dev[k]) > 0
                    else torch.zeros(chain.shape[0], device=chain.device, dtype=dt)
                )
        lp = torch.stack(lps, 1)
        return (lp, torch.stack(means, 1)) if return_means else lp

    def sample(
        self, feats: HMEFFeatures, group: int, generator: torch.Generator | None = None, model: HMEF | None = None
    ):
        """G SDE samples per scene.

        Returns ``trajectories (B, G, T, 3)`` (metres, ego frame), ``chain (B, G, K+1, T, D)``
        (normalised) and ``log_prob (B, G, K)``.
        """
        model = model or self.actor
        with torch.no_grad(), exact_mode(model):
            cond = model.encode_condition(feats).repeat_interleave(group)
        traj, chain, lp = self.sample_rows(cond, generator, model)
        b = cond.batch_size // group
        return (
            traj.reshape(b, group, *traj.shape[1:]),
            chain.reshape(b, group, *chain.shape[1:]),
            lp.reshape(b, group, -1),
        )

    def log_prob(
        self,
        feats: HMEFFeatures,
        chain: torch.Tensor,
        model: HMEF | None = None,
        return_means: bool = False,
        steps: torch.Tensor | None = None,
    ):
        """Recompute ``log_prob (B, G, K')`` of stored chains ``(B, G, K+1, T, D)`` under ``model``
        (default the actor; gradients flow). With ``return_means`` also returns μ ``(B, G, K', T, D)``."""
        model = model or self.actor
        b, g = chain.shape[:2]
        with exact_mode(model):
            cond = model.encode_condition(feats).repeat_interleave(g)
        out = self.log_prob_rows(cond, chain.reshape(b * g, *chain.shape[2:]), model, steps, return_means)
        if return_means:
            return out[0].reshape(b, g, -1), out[1].reshape(b, g, *out[1].shape[1:])
        return out.reshape(b, g, -1)


class ChainActor(TensorDictModuleBase):
    """The SDE chain policy as a TorchRL module (for ``SyncDataCollector`` and friends).

    Reads flat rows ``[N]``: ``features`` (a TensorDict of :data:`FEATURE_KEYS`, one scene per row)
    and optionally ``scene_index (N,)`` (rows of the same scene are encoded once). Writes
    ``action (N, T, 3)`` float32 metres (the scene-replay env's action), ``action_log_prob (N, K)``
    (per denoising step, the sampling values that :meth:`FlowSDEPolicy.log_prob_rows` recomputes)
    and ``chain (N, K+1, T, D)``. ``generator`` makes the samples reproducible (its state is part
    of an exact resume). ``features_fn(td) -> HMEFFeatures`` replaces the ``features`` lookup, e.g.
    to run the frozen VLM on raw observations.
    """

    def __init__(self, policy: FlowSDEPolicy, generator: torch.Generator | None = None, features_fn=None):
        super().__init__()
        self.policy, self.generator, self.features_fn = policy, generator, features_fn
        self.in_keys = [("features", k) for k in FEATURE_KEYS] + ["scene_index"] if features_fn is None else []
        self.out_keys = ["action", "action_log_prob", "chain"]

    @torch.no_grad()
    def forward(self, td: TensorDictBase) -> TensorDictBase:
        shape = td.batch_size
        flat = td.reshape(-1)
        feats = (
            self.features_fn(flat)
            if self.features_fn is not None
            else HMEFFeatures.from_tensors(dict(flat["features"].items()))
        )
        cond = encode_rows(self.policy.actor, feats, flat.get("scene_index", None))
        traj, chain, lp = self.policy.sample_rows(cond, self.generator)
        td.set("action", traj.float().reshape(*shape, *traj.shape[1:]))
        td.set("action_log_prob", lp.reshape(*shape, lp.shape[-1]))
        td.set("chain", chain.reshape(*shape, *chain.shape[1:]))
        return td


def make_collector(env, actor: ChainActor, frames_per_batch: int, total_frames: int = -1, workers: int = 0, **kwargs):
    """The RL jobs' TorchRL collector. ``workers = 0``: a single-process collector (``Collector`` in
    torchrl >= 0.11, else ``SyncDataCollector``) on ``env``, an env or a function that makes one;
    ``workers > 0``: a ``MultiAsyncCollector`` of that many processes, each running ``env()``."""
    from torchrl.collectors import MultiAsyncCollector

    try:
        from torchrl.collectors import Collector
    except ImportError:  # older torchrl
        from torchrl.collectors import SyncDataCollector as Collector
    import inspect

    if workers:
        return MultiAsyncCollector(
            [env] * workers,
            actor,
            frames_per_batch=frames_per_batch,
            total_frames=total_frames,
            auto_register_policy_transforms=False,
            **kwargs,
        )
    if callable(env) and not hasattr(env, "rollout"):  # a factory, not a TorchRL env
        env = env()
    if "auto_register_policy_transforms" in inspect.signature(Collector.__init__).parameters:
        kwargs.setdefault("auto_register_policy_transforms", False)  # the chain policy needs no env transforms
    return Collector(env, actor, frames_per_batch=frames_per_batch, total_frames=total_frames, **kwargs)


def load_finetuned(path: Path | str, stage: str, load_parent, device: str = "cpu"):
    """A fine-tuned checkpoint's planner: ``load_parent(parent, device)`` on the checkpoint that
    ``meta.json`` names as its parent (found again when the run was moved or copied, see
    :func:`~coworld_rl.checkpoint.locate_recorded`), with this checkpoint's ``actor.*`` HMEF weights."""
    ckpt = load_checkpoint(find_checkpoint(path), stage=stage)
    parent = locate_recorded(
        ckpt.meta.get("parent"),
        "parent",
        ckpt.path / "meta.json",
        run_root=ckpt.path.parent.parent,
        sha256s=recorded_parent_shas(ckpt.meta) or None,
    )
    planner = load_parent(parent, device)
    state = {k[len("actor.") :]: v for k, v in ckpt.state_dict.items() if k.startswith("actor.")}
    missing, unexpected = planner.hmef.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(
            f"{ckpt.path / 'model.safetensors'}: weights do not fit the parent HMEF "
            f"(missing {missing[:5]}, unexpected {unexpected[:5]})"
        )
    return planner.eval()


def load_planner(path: Path | str, device: str = "cpu") -> HMEFPlanner:
    """Registry entry for stage "rl": the Stage 3 planner named by ``meta.json``'s parent, with
    the fine-tuned HMEF weights of this checkpoint."""
    return load_finetuned(path, "rl", load_stage3, device)


__all__ = [
    "FEATURE_KEYS",
    "ChainActor",
    "FlowSDEPolicy",
    "SDEConfig",
    "encode_rows",
    "exact_mode",
    "make_collector",
    "gaussian_log_prob",
    "load_finetuned",
    "load_planner",
    "scene_noise",
    "sde_mean",
    "sigma_grid",
    "step_std",
]
