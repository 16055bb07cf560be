"""``coworld-rl rl ppo`` (alias ``rl --mode closed-loop``): PPO on HMEF's denoising chain in the live PlanningEnv.

The planner drives ``coworld/Planning-v0`` (envs/planning.py): every env step it sees an
observation (ego frame, history, speed, acceleration, command), plans an (8, 3) ego-frame
trajectory with the Flow-GRPO SDE chain (:class:`~coworld_rl.rl.policy.FlowSDEPolicy`), the ego
tracks its first 0.5 s, and the env pays a PDMS-shaped step reward. One iteration::

    collector (TorchRL; ``workers`` processes, or in-process for 0)
        ChainActor: obs -> frozen VLM + teachers -> features -> SDE chain
                    -> action (8, 3) m, chain (K+1, 8, 3) normalised, action_log_prob (K,)
        -> a rollout of ``frames_per_batch`` env steps, time last
    features of s_t and s_{t+1} (frozen, no grad) -> critic V -> GAE over env steps (value.py)
    env-step advantage A_t -> per denoising step A_t·γ_d^{K−1−k} (DPPO's two-level MDP, value.py)
    epochs × minibatches of env steps: ClosedLoopPPOLoss (clipped chain ratio + KL to the frozen
    start + value loss [+ DAgger: the Stage 3 loss on the expert's plans of the visited states]),
    AdamW on the actor and the critic (two learning rates)
    -> collector.update_policy_weights_()

The env (:mod:`coworld_rl.envs.training`) never imports models: observations reach the models only
through :func:`~coworld_rl.rl.observations.observation_batch`.
``OUT/rl-closed/checkpoint`` (stage ``rl-closed``, parent = the start checkpoint: a Stage 3 or an
open-loop ``rl`` checkpoint) holds the actor (``actor.*``) and critic (``critic.*``) weights and is
written atomically every ``ckpt_every`` iterations with the optimiser, the iteration and the RNG
states; a killed run resumes there. It loads as a planner through the registry (deterministic ODE).

Reproducibility: each iteration's collection is seeded from ``(seed, iteration)`` (env seeds and
the policy's sampling noise, ``reset_at_each_iter``), so with ``workers = 0`` a resumed run
repeats the uninterrupted run exactly. With workers the seeds are the same but the asynchronous
collector's batch order is not, so runs are reproducible only statistically.
"""

from __future__ import annotations

import functools
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from coworld_rl.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint, to_jsonable
from coworld_rl.config import cli, seed_everything
from coworld_rl.data import atomic_write_json
from coworld_rl.envs.training import INFO_KEYS, LABEL_KEY, PLANNING_ID, POLICY_KEYS, TrainingEnv, make_env
from coworld_rl.eval import closed_loop as closed_loop_eval_job
from coworld_rl.integrity import check_finite_params, lock_run_dir, nonfinite_step
from coworld_rl.models.registry import planner_from_checkpoint
from coworld_rl.rl.dagger import aggregate, demonstrations, load_replay, replay_update, save_replay_part
from coworld_rl.rl.observations import (
    _command_index,
    chain_actor,
    features_of_observations,
    observation_batch,
    observation_features,
)
from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig, load_finetuned, make_collector
from coworld_rl.rl.value import ClosedLoopPPOLoss, ValueHead, env_step_gae
from coworld_rl.runlog import MetricsLogger
from coworld_rl.trainer import check_resume_config, job_trainer_state, restore_rng, sum_losses

__all__ = [  # the env and observation pieces are re-exported for the old coworld_rl.rl.closed_loop imports
    "INFO_KEYS",
    "LABEL_KEY",
    "PLANNING_ID",
    "POLICY_KEYS",
    "TrainingEnv",
    "_command_index",
    "chain_actor",
    "features_of_observations",
    "make_env",
    "observation_batch",
    "observation_features",
]

STAGE = "rl-closed"
PROG = "coworld-rl rl ppo"


@dataclass
class PPOConfig:
    """Closed-loop PPO over the chain (DPPO's two-level MDP; see coworld_rl/rl/value.py)."""

    gamma: float = 0.9
    """Env-step discount (one step = 0.5 s; 0.9 ≈ a 5 s horizon)."""
    lmbda: float = 0.9
    """GAE λ over env steps."""
    train_steps: int = 0
    """Train only the last K′ denoising steps (DPPO's ``ft_denoising_steps``; 0 = all K)."""
    gamma_denoise: float = 0.8
    """Denoising discount: denoising step k of an env step gets A_t·γ_d^{K−1−k}."""
    clip_epsilon: float = 0.2
    """PPO clip on the per-step ratio of the summed 24-dim log-density."""
    kl_coef: float = 0.01
    """β of the exact KL between the actor's and the frozen start's step Gaussians."""
    vf_coef: float = 0.5
    """Weight of ½·(V − R)²."""
    value_clip: float = 0.0
    """PPO2 value clipping around the rollout's value (0 = off)."""
    normalize_advantage: bool = True
    """Standardise A over each iteration's batch (DPPO does)."""
    epochs: int = 2
    """Passes over one iteration's env steps."""
    minibatch: int = 32
    """Env steps per gradient step (each with all K denoising steps)."""
    lr: float = 3e-5
    """AdamW learning rate of the actor (the HMEF head)."""
    critic_lr: float = 1e-3
    """AdamW learning rate of the critic."""
    grad_clip: float = 1.0
    """Gradient-norm clip (actor and critic separately)."""
    critic_warmup: int = 1
    """First iterations that train only the critic (a random critic gives random advantages)."""
    target_kl: float = 0.0
    """Stop an iteration's epochs once a minibatch's approx_kl (k3, per row and step) exceeds this
    (DPPO's ``target_kl``; 0 = off)."""
    dagger_coef: float = 0.0
    """DAgger-style imitation (0 = off, and no labels are requested): > 0 asks the env for the expert's
    plan at every visited state (``info["expert_plan"]``, PlanningEnv's ``expert_labels``: an extra 4 s
    IDM/MOBIL simulation per env step) and adds ``loss_dagger`` = this × the Stage 3 loss (diffusion +
    fusion) of the actor on the rollout's frozen features and those plans, in the iterations that train
    the actor (after ``critic_warmup``). The presets use :data:`DAGGER_COEF`."""
    dagger_replay: int = 0
    """DAgger's aggregated dataset (Ross et al., 2011; 0 = off): after each actor iteration's PPO
    epochs, this many extra minibatches (``minibatch`` states each, drawn with replacement) of
    ``loss_dagger`` alone on every state labelled so far in the run, not only this batch's. They are
    not cut by ``target_kl``: the on-policy term stops with the PPO epochs, often after 2-4
    minibatches. Each iteration's labelled states (frozen features and plans) are also written to
    ``OUT/rl-closed/dagger_replay/ITER.safetensors``, so a resumed run rebuilds the dataset and ends
    where an unkilled one would. Needs ``dagger_coef > 0``."""
    dagger_demos: int = 0
    """DAgger's D₀ (0 = off, -1 = all): the aggregated dataset starts with this many of the start's
    training scenes, their frozen features and logged futures (the expert's demonstrations;
    ``dagger.demonstrations``), so the replay keeps imitating the scenes Stage 3 learned from beside
    the visited states. Needs ``dagger_replay``."""

    def __post_init__(self) -> None:
        for name in ("gamma", "lmbda", "gamma_denoise"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"PPOConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        if self.train_steps < 0:
            raise ValueError(f"PPOConfig.train_steps must be >= 0, got {self.train_steps}")
        for name in ("epochs", "minibatch"):
            if getattr(self, name) < 1:
                raise ValueError(f"PPOConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in (
            "clip_epsilon",
            "kl_coef",
            "vf_coef",
            "value_clip",
            "lr",
            "critic_lr",
            "grad_clip",
            "critic_warmup",
            "target_kl",
            "dagger_coef",
            "dagger_replay",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"PPOConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.dagger_replay and not self.dagger_coef:
            raise ValueError(
                f"PPOConfig.dagger_replay = {self.dagger_replay} needs dagger_coef > 0 (the labels and the term's "
                f"weight)"
            )
        if self.dagger_demos < -1:
            raise ValueError(f"PPOConfig.dagger_demos must be >= 0 or -1 (all), got {self.dagger_demos}")
        if self.dagger_demos and not self.dagger_replay:
            raise ValueError(
                f"PPOConfig.dagger_demos = {self.dagger_demos} needs dagger_replay > 0 (they join its dataset)"
            )


@dataclass
class PPOJobConfig:
    """Closed-loop PPO fine-tuning of a Stage 3 (or open-loop RL) planner in PlanningEnv."""

    start: Path = Path("runs/tiny/stage3")
    """Checkpoint (or run folder) to fine-tune: a Stage 3 or an open-loop ``rl`` checkpoint."""
    out: Path = Path("runs/tiny")
    """Run folder; this job writes ``OUT/rl-closed``."""
    env_id: str = "coworld/Planning-v0"
    """Gymnasium id of the env (``module:Id`` imports ``module`` first). For ``coworld/Planning-v0``
    every episode draws its family from ``families`` and its seed from ``train_seeds``."""
    families: tuple[str, ...] = ("highway", "merge", "intersection", "roundabout")
    """Scenario families training episodes are drawn from (uniformly)."""
    train_seeds: tuple[int, int] = (0, 5_000_000)
    """Episode seeds [low, high) of training: the train range of ``collect`` (val starts at 5e6,
    test at 1e7), so the held-out evaluation seeds are never trained on."""
    env_kwargs: str = "{}"
    """JSON object of extra PlanningConfig keyword arguments (e.g. ``{"horizon_s": 10}``)."""
    workers: int = 2
    """Collector processes (MultiAsyncCollector, one env each); 0 collects in this process."""
    num_envs: int = 8
    """Episodes in lockstep per collector env (:func:`coworld_rl.envs.vector.batched_env`): the policy
    samples the SDE chain for all of them in one forward pass; an iteration's ``frames_per_batch``
    env steps are ``num_envs`` rows of ``frames_per_batch / num_envs`` steps (1 = one episode at a time)."""
    iterations: int = 8
    """PPO iterations (collect → advantages → update)."""
    frames_per_batch: int = 64
    """Env steps per iteration (per worker batch with workers)."""
    max_frames_per_traj: int = 0
    """Cut episodes after this many steps (0 = the env's own horizon)."""
    sde: SDEConfig = field(default_factory=SDEConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    feature_batch: int = 32
    """Observations per batch when computing frozen features for the update."""
    data: Path | None = None
    """Scene data of ``ppo.dagger_demos`` (None: the Stage 3 run's own ``data``)."""
    eval_episodes: int = 0
    """After training, drive the start and the result on this many held-out episodes per family
    (coworld_rl.eval.closed_loop, the same seeds for both; 0 = skip)."""
    eval_seed_start: int = 5_000_000
    """First seed of that evaluation: the val range (settings are chosen there); the final numbers
    use the test range (10_000_000, ``coworld-rl eval closed-loop``'s default)."""
    ckpt_every: int = 1
    """Iterations between checkpoints (the last always writes one)."""
    seed: int = 0
    device: str = "cpu"
    threads: int = 1
    """torch CPU threads of the learner (0 keeps torch's default); workers use 1."""

    def __post_init__(self) -> None:
        for name in ("iterations", "frames_per_batch", "feature_batch", "ckpt_every", "num_envs"):
            if getattr(self, name) < 1:
                raise ValueError(f"PPOJobConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.frames_per_batch % self.num_envs:
            raise ValueError(
                f"PPOJobConfig.frames_per_batch ({self.frames_per_batch}) must be a multiple of "
                f"num_envs ({self.num_envs})"
            )
        for name in ("workers", "max_frames_per_traj", "eval_episodes", "eval_seed_start", "threads"):
            if getattr(self, name) < 0:
                raise ValueError(f"PPOJobConfig.{name} must be >= 0, got {getattr(self, name)}")
        self.families = tuple(self.families)
        if not self.families:
            raise ValueError("PPOJobConfig.families must name at least one family")
        if not 0 <= self.train_seeds[0] < self.train_seeds[1]:
            raise ValueError(
                f"PPOJobConfig.train_seeds must be [low, high) with 0 <= low < high, got {self.train_seeds}"
            )
        try:
            kw = json.loads(self.env_kwargs)
        except json.JSONDecodeError as e:
            raise ValueError(f"PPOJobConfig.env_kwargs is not JSON: {self.env_kwargs!r} ({e})") from e
        if not isinstance(kw, dict):
            raise ValueError(f"PPOJobConfig.env_kwargs must be a JSON object, got {self.env_kwargs!r}")


DAGGER_COEF = 0.5
"""The presets' ``ppo.dagger_coef``: the weight of the DAgger imitation term (the Stage 3 loss on the
expert's plans for the visited states) beside the PPO loss. PPO alone does not move the closed-loop score
of a Stage 3 start, and the term on each batch's states alone showed no confirmed gain, hence
:data:`DAGGER_REPLAY`. Chosen on val; the measurements are in docs/history_from_docstrings.md."""


DAGGER_REPLAY = 48
"""The presets' ``ppo.dagger_replay`` (with lr 3e-4): extra minibatches per actor iteration of the DAgger
term alone on every state labelled so far in the run (DAgger's aggregated dataset), so the imitation does
not stop with the PPO epochs. On the visited states only, the open-loop PDMS drops; :data:`DAGGER_DEMOS`
adds Stage 3's training scenes to the dataset. Chosen on val and checked by a pre-registered test run
(docs/experiments/007-dagger-replay.md; results in docs/history_from_docstrings.md)."""


DAGGER_DEMOS = -1
"""The tiny preset's ``ppo.dagger_demos``: all of Stage 3's training scenes (-1) start the aggregated dataset
(DAgger's D₀): the imitation keeps the logged scenes' expert plans beside the visited states, which keeps
most of Stage 3's open-loop PDMS (docs/experiments/009-dagger-demos.md; results in
docs/history_from_docstrings.md). The ``full`` preset keeps 0: its 100k training scenes' features would not
fit the replay in memory."""


def tiny() -> PPOJobConfig:
    """The 2-core recipe: 40 iterations of 48 env steps (10 s episodes) from Stage 3, in-process
    collection (spawning workers costs minutes on 2 loaded cores), the DAgger term with its
    aggregated dataset (48 extra minibatches per iteration; it starts with Stage 3's training
    scenes), a small clipped and KL-stopped PPO step, and the closed-loop evaluation of the start
    and the result on 8 val-seed episodes per family."""
    return PPOJobConfig(
        workers=0,
        num_envs=1,  # 48 steps an iteration from fresh episodes: 8 lockstep rows would see only their first 3 s
        iterations=40,
        frames_per_batch=48,
        env_kwargs='{"horizon_s": 10}',
        eval_episodes=8,
        ppo=PPOConfig(
            lr=3e-4,
            epochs=2,
            minibatch=12,
            clip_epsilon=0.1,
            target_kl=0.05,
            critic_warmup=2,
            dagger_coef=DAGGER_COEF,
            dagger_replay=DAGGER_REPLAY,
            dagger_demos=DAGGER_DEMOS,
        ),
    )


def full() -> PPOJobConfig:
    return PPOJobConfig(
        start=Path("runs/full/stage3"),
        out=Path("runs/full"),
        workers=8,
        iterations=200,
        frames_per_batch=256,
        ppo=PPOConfig(minibatch=64, epochs=4, dagger_coef=DAGGER_COEF, dagger_replay=DAGGER_REPLAY),
        device="cuda",
        threads=0,
    )


PRESETS = {"tiny": tiny, "full": full}


def iteration_seed(seed: int, iteration: int) -> int:
    return (seed * 1_000_003 + iteration * 7919) % (2**31 - 1)


def ppo_collector(cfg: PPOJobConfig, actor, total_frames: int, seed: int):
    """The closed-loop collector (:func:`~coworld_rl.rl.policy.make_collector`): in this process for
    ``workers = 0``, else MultiAsyncCollector with one :class:`~coworld_rl.envs.training.TrainingEnv` per worker."""
    env_fn = functools.partial(
        make_env, cfg.env_id, cfg.env_kwargs, 1, cfg.families, cfg.train_seeds, cfg.ppo.dagger_coef > 0, cfg.num_envs
    )
    collector = make_collector(
        env_fn,
        actor,
        cfg.frames_per_batch,
        total_frames,
        workers=cfg.workers,
        reset_at_each_iter=True,
        max_frames_per_traj=cfg.max_frames_per_traj or None,
    )
    collector.set_seed(seed)
    return collector


# ----------------------------------------------------------------------------------- advantages
def _next_is_following(batch: TensorDict) -> torch.Tensor:
    """``[..., T]`` bool: s_{t+1} is the observation of step t+1 of the same rollout row (so its
    value need not be computed twice)."""
    done = batch["next", "done"].squeeze(-1)
    same = torch.zeros_like(done)
    ids = batch.get(("collector", "traj_ids"), None)
    cont = ~done[..., :-1]
    if ids is not None:
        cont = cont & (ids[..., :-1] == ids[..., 1:])
    same[..., :-1] = cont
    return same


@torch.no_grad()
def rollout_tensordict(
    batch: TensorDict, policy: FlowSDEPolicy, critic: ValueHead, obs_keys: list[str], cfg: PPOJobConfig
) -> tuple[TensorDict, dict[str, float]]:
    """Collected batch ``[..., T]`` -> the flat ``[N]`` training TensorDict of ClosedLoopPPOLoss.

    Computes the frozen features of every s_t (and of the s_{t+1} that are not the next row's s_t),
    V, GAE over env steps, and (optionally) standardised advantages. With ``ppo.dagger_coef > 0`` it
    also keeps the expert's plan of every s_t (:data:`LABEL_KEY`) and logs ``rollout/dagger_ade``: the
    mean distance (m) between the sampled plan and the expert's, over the 8 poses.
    """
    shape = batch.batch_size
    flat = batch.reshape(-1)
    feats = observation_features(policy.planner, flat.select(*obs_keys), cfg.feature_batch)
    v = critic(feats).view(shape)
    follow = _next_is_following(batch)
    v_next = torch.zeros_like(v)
    v_next[..., :-1] = v[..., 1:]
    need = ~follow.reshape(-1)
    if need.any():
        nf = observation_features(policy.planner, flat["next"].select(*obs_keys)[need], cfg.feature_batch)
        v_next.view(-1)[need] = critic(nf)
    batch.set("state_value", v[..., None])
    batch.set(("next", "state_value"), v_next[..., None])
    env_step_gae(batch, cfg.ppo.gamma, cfg.ppo.lmbda)
    adv = batch["advantage"].reshape(-1)
    logs = {"rollout/advantage_std": float(adv.std()), "rollout/value_mean": float(v.mean())}
    if cfg.ppo.normalize_advantage and adv.numel() > 1:
        adv = (adv - adv.mean()) / adv.std().clamp_min(1e-6)
    td = TensorDict(
        {
            "chain": flat["chain"],
            "action_log_prob": flat["action_log_prob"],
            "advantage": adv,
            "value_target": batch["value_target"].reshape(-1),
            "state_value": v.reshape(-1),
            "features": TensorDict(feats.tensors(), batch_size=[flat.batch_size[0]]),
        },
        batch_size=[flat.batch_size[0]],
    )
    if cfg.ppo.dagger_coef > 0:  # the label of s_t (the root's observation), reused with s_t's features
        if LABEL_KEY not in flat.keys():
            raise KeyError(
                f"closed loop: ppo.dagger_coef > 0 needs the env's info[{LABEL_KEY!r}] (an env that "
                f"accepts expert_labels=True); the rollout holds {sorted(map(str, flat.keys()))}"
            )
        label = flat[LABEL_KEY].float()
        td.set(LABEL_KEY, label)
        ade = (flat["action"][..., :2].float() - label[..., :2]).norm(dim=-1).mean(-1)  # NaN: unlabelled
        logs["rollout/dagger_ade"] = float(ade.nanmean())
    return td, logs


def rollout_logs(batch: TensorDict) -> dict[str, float]:
    """Step reward (and its parts), completed-episode return / length and termination rate of one batch."""
    r = batch["next", "reward"].reshape(-1).float()
    done = batch["next", "done"].reshape(-1)
    term = batch["next", "terminated"].reshape(-1)
    logs = {
        "rollout/step_reward": float(r.mean()),
        "rollout/episodes_done": float(done.sum()),
        "rollout/terminated_rate": float(term.float().sum() / done.float().sum().clamp_min(1)),
    }
    nxt = batch["next"]
    for k in INFO_KEYS:  # reward parts and events per step (TrainingEnv's info)
        if k in nxt.keys():
            logs[f"rollout/{k}"] = float(nxt[k].float().mean())
    ids = batch.get(("collector", "traj_ids"), None)
    if ids is not None and done.any():
        ids = ids.reshape(-1)
        ended = ids[done].unique()
        rets = torch.stack([r[ids == i].sum() for i in ended])
        lens = torch.stack([(ids == i).sum() for i in ended]).float()
        logs["rollout/episode_return"], logs["rollout/episode_len"] = float(rets.mean()), float(lens.mean())
    return logs


# ----------------------------------------------------------------------------------- update
def update(
    loss_module: ClosedLoopPPOLoss,
    optim: torch.optim.Optimizer,
    td: TensorDict,
    cfg: PPOJobConfig,
    generator: torch.Generator,
    critic_only: bool,
) -> dict[str, float]:
    """``epochs`` passes of minibatch updates; returns the mean of every logged entry."""
    actor_params = [p for p in loss_module.chain_loss.policy.actor.parameters() if p.requires_grad]
    critic_params = list(loss_module.critic.parameters())
    sums: dict[str, list[float]] = {}
    stop = False
    for _ in range(cfg.ppo.epochs):
        if stop:
            break
        order = torch.randperm(td.batch_size[0], generator=generator)
        for start in range(0, len(order), cfg.ppo.minibatch):
            mb = td[order[start : start + cfg.ppo.minibatch]]
            out = loss_module.value_terms(mb) if critic_only else dict(loss_module(mb).items())
            optim.zero_grad(set_to_none=True)
            sum_losses(out).backward()
            gn_a = (
                torch.nn.utils.clip_grad_norm_(actor_params, cfg.ppo.grad_clip) if not critic_only else torch.zeros(())
            )
            gn_c = torch.nn.utils.clip_grad_norm_(critic_params, cfg.ppo.grad_clip)
            if nonfinite_step(sum_losses(out), gn_a + gn_c, optim):  # NaN guard: no step on a NaN loss / gradient
                sums.setdefault("skipped_nonfinite", []).append(1.0)
                continue
            optim.step()
            for k, v in out.items():
                sums.setdefault(k, []).append(float(v.detach()))
            sums.setdefault("grad_norm_actor", []).append(float(gn_a))
            sums.setdefault("grad_norm_critic", []).append(float(gn_c))
            if cfg.ppo.target_kl and not critic_only and float(out["approx_kl"]) > cfg.ppo.target_kl:
                stop = True
                break
    check_finite_params(loss_module, "closed-loop PPO update")
    logs = {f"train/{k}": sum(v) / len(v) for k, v in sums.items() if k != "skipped_nonfinite"}
    logs["train/minibatches"] = float(len(sums.get("grad_norm_critic", [])))
    if "skipped_nonfinite" in sums:
        logs["train/skipped_nonfinite"] = float(len(sums["skipped_nonfinite"]))
    return logs


# ----------------------------------------------------------------------------------- checkpoints
RESUME_MAY_DIFFER = frozenset({"iterations", "ckpt_every", "threads", "workers", "eval_episodes", "eval_seed_start"})
"""PPOJobConfig fields a resume may change (extend the run, checkpoint cadence, threads, collector
processes — with workers a run is reproducible only statistically anyway — and the post-training
evaluation); any other change is refused."""


def load_planner(path: Path | str, device: str = "cpu"):
    """Registry entry for stage "rl-closed": the start checkpoint's planner (Stage 3 or rl, through
    the registry) with this checkpoint's fine-tuned HMEF weights."""
    return load_finetuned(path, STAGE, planner_from_checkpoint, device)


def closed_loop_eval(start: Path, result: Path, cfg: PPOJobConfig) -> dict:
    """The start and the result driven by ``coworld_rl.eval.closed_loop`` on the same held-out seeds
    (``eval_seed_start + i`` per family; ``workers`` processes; the table pairs the result with the start); writes
    ``OUT/rl-closed/closed_loop/`` and returns
    ``{"before": overall, "after": overall}`` (CL score, collision, off-road, completion, ...)."""
    ecfg = closed_loop_eval_job.ClosedLoopEvalConfig(
        episodes=cfg.eval_episodes,
        families=cfg.families,
        seed_start=cfg.eval_seed_start,
        out=str(Path(cfg.out) / STAGE / "closed_loop"),
        device=cfg.device,
        threads=cfg.threads or 1,
        workers=max(1, cfg.workers),
        against=closed_loop_eval_job.make_name(str(start)),
    )
    before, after = closed_loop_eval_job.run(ecfg, planners=[str(start), str(result)], **json.loads(cfg.env_kwargs))
    return {
        "before": before["overall"],
        "after": after["overall"],
        "seed_start": cfg.eval_seed_start,
        "episodes_per_family": cfg.eval_episodes,
    }


# ----------------------------------------------------------------------------------- the loop
def run(cfg: PPOJobConfig) -> dict:
    """Fine-tune ``cfg.start`` in closed loop; returns ``{"start", "iterations"[, "closed_loop"]}``
    (also ``OUT/rl-closed/summary.json``)."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    run_dir = Path(cfg.out) / STAGE
    ckpt_dir = run_dir / "checkpoint"
    start_ckpt = find_checkpoint(cfg.start).resolve()
    planner = planner_from_checkpoint(start_ckpt, cfg.device)
    policy = FlowSDEPolicy(planner, cfg.sde).to(cfg.device)
    policy.actor.eval().requires_grad_(True)  # eval: no dropout, so stored log-probs are exact
    critic = ValueHead(policy.actor.dims).to(cfg.device)
    loss_module = ClosedLoopPPOLoss(
        policy,
        critic,
        cfg.ppo.clip_epsilon,
        cfg.ppo.kl_coef,
        cfg.ppo.gamma_denoise,
        cfg.ppo.vf_coef,
        cfg.ppo.value_clip,
        cfg.ppo.train_steps,
        cfg.ppo.dagger_coef,
    )
    optim = torch.optim.AdamW(
        [
            {"params": [p for p in policy.actor.parameters() if p.requires_grad], "lr": cfg.ppo.lr},
            {"params": list(critic.parameters()), "lr": cfg.ppo.critic_lr},
        ],
        weight_decay=0.0,
    )
    gen = torch.Generator().manual_seed(cfg.seed)
    resuming = (ckpt_dir / "trainer.pt").is_file()
    if resuming:  # before config.json is rewritten, so a refused resume leaves the run as it was
        check_resume_config(ckpt_dir, cfg, RESUME_MAY_DIFFER, STAGE)
    run_lock = lock_run_dir(run_dir)  # a second job into this --out stops here, before it writes anything
    atomic_write_json(run_dir / "config.json", to_jsonable(cfg))  # a kill mid-write must not break the resume check

    start = 0
    replay: TensorDict | None = None  # DAgger's aggregated dataset (ppo.dagger_replay)
    if resuming:
        ck = load_checkpoint(ckpt_dir, stage=STAGE)
        policy.actor.load_state_dict({k[6:]: v for k, v in ck.state_dict.items() if k.startswith("actor.")})
        critic.load_state_dict({k[7:]: v for k, v in ck.state_dict.items() if k.startswith("critic.")})
        state = ck.trainer_state()
        optim.load_state_dict(state["optim"])
        restore_rng(state, {"generator": gen}, str(ckpt_dir / "trainer.pt"))
        start = int(state["iteration"])
        if cfg.ppo.dagger_replay:
            replay = load_replay(run_dir, start)
        print(f"{STAGE}: resuming {ckpt_dir} at iteration {start}", file=sys.stderr)
    if cfg.ppo.dagger_demos:  # D₀ first, then the visited states in iteration order (as an unkilled run)
        demos = demonstrations(
            start_ckpt, cfg.ppo.dagger_demos, planner, cfg.data, cfg.feature_batch, cfg.device, cfg.seed
        )
        replay = demos if replay is None else aggregate(demos, replay)

    def save(it: int) -> None:
        state = {f"actor.{k}": v for k, v in policy.actor.state_dict().items()}
        state.update({f"critic.{k}": v for k, v in critic.state_dict().items()})
        save_checkpoint(
            ckpt_dir,
            state_dict=state,
            config=cfg,
            stage=STAGE,
            step=it,
            parent=start_ckpt,
            metrics={"iteration": it},
            trainer_state=job_trainer_state(optim, it, {"generator": gen}),
        )

    logger = MetricsLogger(run_dir, resume_step=start if start else None)
    obs_keys = None
    if start < cfg.iterations:
        probe = make_env(cfg.env_id, cfg.env_kwargs, 0, cfg.families, cfg.train_seeds)
        obs_keys = [k for k in probe.observation_spec.keys() if isinstance(k, str)]  # probed without labels
        probe.close()
        actor = chain_actor(policy)
        total = (cfg.iterations - start) * cfg.frames_per_batch
        collector = ppo_collector(cfg, actor, total, iteration_seed(cfg.seed, start))
        stream = iter(collector)
        bar = tqdm(total=cfg.iterations, initial=start, desc=STAGE, dynamic_ncols=True, leave=False)
        for it in range(start, cfg.iterations):
            t0 = time.time()
            if cfg.workers == 0:  # in-process: this iteration's envs and noise depend on (seed, it) only
                collector.set_seed(iteration_seed(cfg.seed, it))
                torch.manual_seed(iteration_seed(cfg.seed, it))
            batch = next(stream)
            t1 = time.time()
            logs = rollout_logs(batch)
            td, adv_logs = rollout_tensordict(batch, policy, critic, obs_keys, cfg)
            logs.update(adv_logs)
            logs.update(update(loss_module, optim, td, cfg, gen, critic_only=it < cfg.ppo.critic_warmup))
            if cfg.ppo.dagger_replay:
                replay = aggregate(replay, td)
                save_replay_part(run_dir, it + 1, td)
                if it >= cfg.ppo.critic_warmup:
                    logs.update(
                        replay_update(
                            loss_module, optim, replay, cfg.ppo.dagger_replay, cfg.ppo.minibatch, cfg.ppo.grad_clip, gen
                        )
                    )
            collector.update_policy_weights_()
            logs["time/collect_s"], logs["time/update_s"] = t1 - t0, time.time() - t1
            logger.log(it + 1, **logs)
            bar.update(1)
            bar.set_postfix(reward=f"{logs['rollout/step_reward']:.3f}")
            if (it + 1) % cfg.ckpt_every == 0 and it + 1 < cfg.iterations:
                save(it + 1)
        bar.close()
        collector.shutdown()
    save(cfg.iterations)
    logger.close()
    result = {"start": str(start_ckpt), "iterations": cfg.iterations}
    if cfg.eval_episodes:
        result["closed_loop"] = closed_loop_eval(start_ckpt, ckpt_dir, cfg)
    atomic_write_json(run_dir / "summary.json", result)
    run_lock.release()
    return result


def parse(argv: list[str] | None = None) -> PPOJobConfig:
    """The job's config from a command line (``--preset NAME`` plus field overrides)."""
    return cli(PRESETS, argv, prog=PROG, description=__doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> int:
    run(parse(argv))
    return 0
