"""``coworld-rl rl grpo`` (alias ``rl``, ``rl --mode open-loop``): open-loop RL fine-tuning of the HMEF denoising chain
(NAVSIM-style GRPO) in TorchRL.

One iteration::

    SceneReplayEnv.reset   B train scenes, each repeated G times, with their cached frozen features
    ChainActor             G SDE chains per scene -> action (B·G, T, 3), action_log_prob (B·G, K), chain
    SceneReplayEnv.step    batched PDMS scorer -> reward (B·G, 1) and every sub-metric; done
      (the three above are one TorchRL collector batch)
    group-relative advantages over the G samples of each scene; flat groups dropped
    TensorDictReplayBuffer (SamplerWithoutReplacement): inner epochs of minibatches ->
    ChainGRPOLoss (clipped per-step ratio + KL to the frozen base + BC), AdamW on the actor

The actor runs with dropout off everywhere (:func:`~coworld_rl.rl.policy.exact_mode`), so the
first minibatch of every iteration has ratio 1: ``metrics.jsonl`` logs it as ``first/ratio_*``.

Cost (``bench/rl.py``): the loop is compute-bound in the HMEF denoiser: sampling is K forward passes
over B·G rows, and the update is K′ forward + backward passes over the same rows (the tiny
preset's HMEF: about 6 MFLOP forward per row and step, 13 backward). Only the trained steps are
recomputed and the frozen base runs only when ``kl_coef > 0``. ``--grpo.train-steps K′`` is the
big lever, and it changes the objective: the earlier steps are sampled but not trained.

Before the first and after the last iteration the deterministic planner (ODE, fixed per-scene
noise) is scored on the evaluation split (``test``, or ``val`` while tuning): the "w/o RL" and
"w/ RL" rows of one run, written to ``OUT/rl/{summary.json, tables.md, per_scene.json}``.
``OUT/rl/checkpoint`` (stage "rl", parent = the Stage 3 checkpoint) is written atomically every
``ckpt_every`` iterations with the optimiser and every RNG the loop draws from; a resumed run
continues bit for bit, and refuses a checkpoint whose config differs (naming the fields).
"""

from __future__ import annotations

import json
import sys
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from tqdm.auto import tqdm

from coworld_rl.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint, to_jsonable
from coworld_rl.config import cli, seed_everything
from coworld_rl.data import SUBSETS, atomic_write_bytes, atomic_write_json, load_scenes, resolve_subset
from coworld_rl.envs.replay import SceneReplayEnv
from coworld_rl.eval.evaluate import score_planner, summarize
from coworld_rl.eval.tables import table1, table2
from coworld_rl.integrity import check_finite_params, lock_run_dir, nonfinite_step
from coworld_rl.models import hmef
from coworld_rl.pretrain.stage3 import stored_features
from coworld_rl.rewards.shaping import RewardConfig
from coworld_rl.rl.loss import ChainGRPOLoss, group_advantages
from coworld_rl.rl.policy import ChainActor, FlowSDEPolicy, SDEConfig, make_collector
from coworld_rl.runlog import MetricsLogger
from coworld_rl.trainer import check_resume_config, job_trainer_state, restore_rng, sum_losses

PROG = "coworld-rl rl grpo"
RESUME_MAY_DIFFER = ("iterations", "ckpt_every", "threads")
"""Config fields a resume may change (extend the run, checkpoint more often, other thread count)."""
EVAL_SPLITS = ("test", "val")


@dataclass
class GRPOConfig:
    """The clipped chain objective."""

    clip_epsilon: float = 0.2
    """PPO clip on the per-step ratio of the summed 24-dim log-density."""
    kl_coef: float = 0.01
    """β of the closed-form KL between the actor's and the frozen base's step Gaussians (0 skips the base)."""
    bc_coef: float = 0.1
    """λ_BC of the Stage 3 loss on the ground truth."""
    gamma_denoise: float = 0.8
    """Advantage discount towards early denoising steps, γ^{K−1−k}."""
    std_floor: float = 0.05
    """Floor of the group reward std in the advantage."""
    train_steps: int = 0
    """Train only the last K′ denoising steps (DPPO); 0 trains all K."""

    def __post_init__(self) -> None:
        if self.clip_epsilon <= 0:
            raise ValueError(f"GRPOConfig.clip_epsilon must be > 0, got {self.clip_epsilon}")
        for name in ("kl_coef", "bc_coef", "std_floor", "train_steps"):
            if getattr(self, name) < 0:
                raise ValueError(f"GRPOConfig.{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.gamma_denoise <= 1:
            raise ValueError(f"GRPOConfig.gamma_denoise must be in (0, 1], got {self.gamma_denoise}")


@dataclass
class RLConfig:
    """Open-loop GRPO fine-tuning of a Stage 3 planner."""

    stage3: Path = Path("runs/tiny/stage3")
    """Stage 3 run or checkpoint folder (the planner to fine-tune)."""
    data: Path = Path("data/tiny")
    """Scene data directory."""
    out: Path = Path("runs/tiny")
    """Run folder; this job writes ``OUT/rl``."""
    subset: str = "auto"
    """Scene subset for training and evaluation: ``challenging``, ``all`` or ``auto`` (challenging when listed)."""
    eval_split: str = "test"
    """Split of the w/o and w/ RL rows: ``test`` (final numbers) or ``val`` (tuning; never choose on test)."""
    val_fraction: float = 0.2
    """Without a ``val`` split in the data, this fraction of train episodes is carved off as val
    (and left out of training) when ``eval_split=val``."""
    iterations: int = 40
    """RL iterations (sample → score → update)."""
    scenes_per_iter: int = 32
    """Scenes per iteration (B)."""
    group_size: int = 8
    """Samples per scene (G)."""
    inner_epochs: int = 1
    """Passes over one iteration's samples."""
    minibatch_scenes: int = 16
    """Minibatch size in scenes' worth of rows (minibatch_scenes·G chains, all their trained steps)."""
    lr: float = 1e-4
    """AdamW learning rate of the actor."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    sde: SDEConfig = field(default_factory=SDEConfig)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    eval_limit: int = 0
    """Score at most this many evaluation scenes in the w/o / w/ RL evaluation (0 = all)."""
    train_limit: int = 0
    """Use at most this many train scenes (0 = all)."""
    ckpt_every: int = 10
    """Iterations between checkpoints (the last always writes one)."""
    feature_batch: int = 64
    """Scenes per batch when computing the frozen features."""
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    """torch CPU threads (0 keeps torch's default)."""

    def __post_init__(self) -> None:
        for name in ("iterations", "scenes_per_iter", "group_size", "inner_epochs", "minibatch_scenes", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"RLConfig.{name} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "grad_clip"):
            if not getattr(self, name) > 0:
                raise ValueError(f"RLConfig.{name} must be > 0, got {getattr(self, name)}")
        if self.group_size < 2:
            raise ValueError(f"RLConfig.group_size must be >= 2 for group-relative advantages, got {self.group_size}")
        if self.subset not in SUBSETS:
            raise ValueError(f"RLConfig.subset must be one of {SUBSETS}, got {self.subset!r}")
        if self.eval_split not in EVAL_SPLITS:
            raise ValueError(f"RLConfig.eval_split must be one of {EVAL_SPLITS}, got {self.eval_split!r}")
        if not 0 < self.val_fraction < 1:
            raise ValueError(f"RLConfig.val_fraction must be in (0, 1), got {self.val_fraction}")
        if not 0 < self.lr < float("inf"):
            raise ValueError(f"RLConfig.lr must be > 0, got {self.lr}")


def tiny() -> RLConfig:
    # KL to the frozen base off (ReCogDrive's reference_kl_coeff 0 and DDV2 keep only the BC anchor):
    # it costs one more no-grad pass over every trained step. Literature defaults otherwise
    # (rl_diffusion_report §10.3): G 8, a 0.3, γ 0.8, ε 0.2, lr 1e-4, BC 0.1, one inner epoch.
    # Only the last K′ = 3 of the 10 denoising steps train (DPPO): 1.83x faster per iteration, and on
    # val (2 seeds, docs/experiments/002-rl-knobs-val.sh) +0.4 [-2.5, +4.0] PDMS against all ten.
    return RLConfig(grpo=GRPOConfig(kl_coef=0.0, train_steps=3))


def full() -> RLConfig:
    return RLConfig(
        stage3=Path("runs/full/stage3"),
        data=Path("data/full"),
        out=Path("runs/full"),
        iterations=500,
        scenes_per_iter=64,
        group_size=16,
        device="cuda",
        threads=0,
    )


PRESETS = {"tiny": tiny, "full": full}


# ----------------------------------------------------------------------------------- pieces
def split_scenes(cfg: RLConfig) -> tuple[list, list]:
    """``(train scenes, evaluation scenes)``. ``eval_split=val`` uses the data's val split, or
    carves ``val_fraction`` of the train *episodes* (by a hash of the episode seed) off training."""
    subset = resolve_subset(cfg.data, cfg.subset)
    train = load_scenes(cfg.data, "train", subset)
    if cfg.eval_split == "test":
        evals = load_scenes(cfg.data, "test", subset)
    else:
        try:
            evals = load_scenes(cfg.data, "val", subset)
        except (ValueError, FileNotFoundError, KeyError):
            evals = []
        if not evals:
            is_val = [zlib.crc32(str(int(s.seed)).encode()) % 1000 < cfg.val_fraction * 1000 for s in train]
            evals = [s for s, v in zip(train, is_val) if v]
            train = [s for s, v in zip(train, is_val) if not v]
    if cfg.train_limit:
        train = train[: cfg.train_limit]
    if cfg.eval_limit:
        evals = evals[: cfg.eval_limit]
    if not train or not evals:
        raise SystemExit(
            f"rl: {cfg.data} has {len(train)} train and {len(evals)} {cfg.eval_split} scenes in subset {subset!r}"
        )
    return train, evals


def evaluate(planner, scenes, batch_size: int = 64) -> tuple[dict, list[dict]]:
    """Deterministic-planner ``(summary, per-scene rows)`` on ``scenes``."""
    was = planner.training
    planner.eval()
    rows = score_planner(planner, scenes, batch_size, progress=False)
    planner.train(was)
    summary, extras = summarize(rows, "hmef", scenes[0].split)
    summary["overall"].update(extras["overall"])
    return summary, rows


def rollout_stats(batch: TensorDict, adv: torch.Tensor, keep: torch.Tensor, group: int) -> dict[str, float]:
    """Per-iteration rollout logs: mean of every sub-metric, best-of-G, kept groups, advantage
    spread and the endpoint spread (metres) of each scene's G samples."""
    end = batch["action"][:, -1, :2].reshape(-1, group, 2)
    logs = {f"rollout/{k}": float(v.mean()) for k, v in batch["next", "metrics"].items()}
    reward = batch["next", "reward"].reshape(-1, group)
    logs.update(
        {
            "rollout/reward": float(reward.mean()),
            "rollout/reward_best_of_g": float(reward.max(1).values.mean()),
            "rollout/reward_group_std": float(reward.std(1, unbiased=False).mean()),
            "rollout/groups_kept": float(keep.float().mean()),
            "rollout/adv_abs_mean": float(adv.abs().mean()),
            "rollout/endpoint_spread_m": float((end - end.mean(1, keepdim=True)).norm(dim=-1).mean()),
        }
    )
    return logs


def update(
    loss_module: ChainGRPOLoss,
    optim: torch.optim.Optimizer,
    rb: TensorDictReplayBuffer,
    rows: int,
    minibatch_rows: int,
    cfg: RLConfig,
) -> dict[str, float]:
    """Inner epochs of minibatches from the replay buffer. Returns the mean of every loss entry, and
    ``first/*``: the ratio statistics of the first minibatch (before any update; ratio ≡ 1)."""
    sums: dict[str, list[float]] = {}
    params = [p for p in loss_module.policy.actor.parameters() if p.requires_grad]
    first = {}
    per_epoch = -(-rows // minibatch_rows)
    for _ in range(cfg.inner_epochs * per_epoch):
        out = loss_module(rb.sample())
        loss = sum_losses(dict(out.items()))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        if nonfinite_step(loss, gn, optim):  # NaN guard: no step on a NaN loss or gradient
            sums.setdefault("skipped_nonfinite", []).append(1.0)
            continue
        optim.step()
        if not first:
            first = {f"first/{k}": float(out[k]) for k in ("ratio_dev_max", "ratio_dev_mean", "ratio_min", "ratio_max")}
        for k, v in out.items():
            sums.setdefault(k, []).append(float(v.detach()))
        sums.setdefault("grad_norm", []).append(float(gn))
    check_finite_params(loss_module.policy.actor, "open-loop GRPO update")
    skipped = sums.pop("skipped_nonfinite", None)
    return {
        **first,
        **{f"train/{k}": sum(v) / len(v) for k, v in sums.items()},
        "train/minibatches": len(sums.get("grad_norm", [])),
        **({"train/skipped_nonfinite": float(len(skipped))} if skipped else {}),
    }


class _Timed:
    """Wraps a callable and accumulates its wall time (the sample / score split of a collector batch)."""

    def __init__(self):
        self.seconds = 0.0

    def wrap(self, fn):
        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return fn(*a, **kw)
            finally:
                self.seconds += time.perf_counter() - t0

        return timed

    def take(self) -> float:
        s, self.seconds = self.seconds, 0.0
        return s


def make_learner(policy: FlowSDEPolicy, cfg: RLConfig) -> tuple[ChainGRPOLoss, torch.optim.Optimizer]:
    """The chain loss and AdamW over the actor's trainable parameters."""
    loss_module = ChainGRPOLoss(
        policy, cfg.grpo.clip_epsilon, cfg.grpo.kl_coef, cfg.grpo.bc_coef, cfg.grpo.gamma_denoise, cfg.grpo.train_steps
    )
    optim = torch.optim.AdamW([p for p in policy.actor.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=0.0)
    return loss_module, optim


@dataclass
class Rollouts:
    """The TorchRL side of the loop: env, actor, collector and replay buffer, plus the sample /
    score timers. ``futures (M, T, 3)`` are the ground-truth plans of the env's M scenes (BC)."""

    env: object
    actor: ChainActor
    collector: object
    rb: TensorDictReplayBuffer
    futures: torch.Tensor
    group: int
    scenes: int
    minibatch_rows: int
    t_sample: _Timed
    t_score: _Timed


def make_rollouts(policy: FlowSDEPolicy, train: list, feats, cfg: RLConfig) -> Rollouts:
    """SceneReplayEnv over ``train`` with its cached frozen ``feats``, the ChainActor (generator seeded
    from ``cfg.seed``), a collector of B·G frames per batch, and a replay buffer of one batch."""
    g, b = cfg.group_size, min(cfg.scenes_per_iter, len(train))
    env = SceneReplayEnv(train, g, b, features=feats.tensors(), reward=cfg.reward, seed=cfg.seed, device=cfg.device)
    actor = ChainActor(policy, torch.Generator().manual_seed(cfg.seed * 7919 + 1))
    t_sample, t_score = _Timed(), _Timed()
    actor.forward = t_sample.wrap(actor.forward)
    env._step = t_score.wrap(env._step)
    collector = make_collector(env, actor, frames_per_batch=b * g, total_frames=-1, reset_at_each_iter=True)
    mb_rows = min(cfg.minibatch_scenes, b) * g
    rb = TensorDictReplayBuffer(
        storage=LazyTensorStorage(b * g), sampler=SamplerWithoutReplacement(), batch_size=mb_rows
    )
    futures = torch.stack([torch.from_numpy(s.future) for s in train]).float()
    return Rollouts(env, actor, collector, rb, futures, g, b, mb_rows, t_sample, t_score)


def train_on_batch(
    batch: TensorDict, loss_module: ChainGRPOLoss, optim: torch.optim.Optimizer, ro: Rollouts, cfg: RLConfig
) -> dict[str, float]:
    """One collector batch ``[B·G]`` (rows b·G … b·G+G−1 are scene b's group) -> group advantages,
    flat groups dropped, the replay buffer refilled, :func:`update`. Returns the rollout and update logs."""
    g = ro.group
    b = batch.shape[0] // g
    adv, keep = group_advantages(batch["next", "reward"].reshape(b, g), cfg.grpo.std_floor)
    logs = rollout_stats(batch, adv, keep, g)
    rows = keep.repeat_interleave(g)
    data = batch.select("chain", "action_log_prob", "scene_index", "features")
    data["advantage"] = adv.reshape(-1)
    data["future"] = ro.futures[batch["scene_index"]]
    if bool(rows.any()):
        ro.rb.empty()
        ro.rb.extend(data[rows])
        logs.update(update(loss_module, optim, ro.rb, int(rows.sum()), ro.minibatch_rows, cfg))
    return logs


def result_tables(before: dict, after: dict) -> str:
    rows = [("HMEF w/o RL", before["overall"]), ("HMEF w/ RL", after["overall"])]
    return "## Table 1 layout (PDMS)\n\n" + table1(rows) + "\n\n## Table 2 layout (EPDMS)\n\n" + table2(rows) + "\n"


# ----------------------------------------------------------------------------------- the loop
def run(cfg: RLConfig) -> dict:
    """Fine-tune, evaluate before and after; returns ``{"stage3", "count", "before", "after", ...}``."""
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    run_dir = Path(cfg.out) / "rl"
    ckpt_dir = run_dir / "checkpoint"
    stage3 = find_checkpoint(cfg.stage3).resolve()
    planner = hmef.load_planner(stage3, cfg.device)
    policy = FlowSDEPolicy(planner, cfg.sde).to(cfg.device)
    policy.actor.eval().requires_grad_(True)  # dropout off for the whole run (exact ratios)
    loss_module, optim = make_learner(policy, cfg)
    train, evals = split_scenes(cfg)

    start, before, before_rows, state = 0, None, None, None
    if (ckpt_dir / "trainer.pt").is_file():
        check_resume_config(ckpt_dir, cfg, RESUME_MAY_DIFFER, "rl")
        ck = load_checkpoint(ckpt_dir, stage="rl")
        policy.actor.load_state_dict(
            {k[len("actor.") :]: v for k, v in ck.state_dict.items() if k.startswith("actor.")}
        )
        state = ck.trainer_state()
        optim.load_state_dict(state["optim"])
        start = int(state["iteration"])
        before = ck.meta["metrics"].get("before")
        rows_file = run_dir / "before_rows.json"
        before_rows = json.loads(rows_file.read_text()) if rows_file.is_file() else None
        print(f"rl: resuming {ckpt_dir} at iteration {start}", file=sys.stderr)
    run_lock = lock_run_dir(run_dir)  # noqa: F841 - held until run() returns; a second job stops here
    atomic_write_bytes(
        run_dir / "config.json", (json.dumps(to_jsonable(cfg), indent=2, sort_keys=True) + "\n").encode()
    )
    if before is None or before_rows is None:
        before, before_rows = evaluate(planner, evals)
        atomic_write_json(run_dir / "before_rows.json", before_rows)

    feats = stored_features(stage3, train, **planner.parents) if planner.parents else None  # Stage 3's cache
    if feats is None:
        feats = hmef.compute_features_for(
            train, planner.vlm, planner.teachers, cfg.feature_batch, cfg.device, "rl features"
        )
    ro = make_rollouts(policy, train, feats, cfg)
    env, actor, collector, g, b = ro.env, ro.actor, ro.collector, ro.group, ro.scenes
    if state is not None:  # after the collector's own start-up draws: the run continues bit for bit
        restore_rng(state, {"actor": actor.generator}, str(ckpt_dir / "trainer.pt"))
        env.set_rng_state(state["rng_env"])
    logger = MetricsLogger(run_dir, resume_step=start if start else None)

    def save(it: int, after: dict | None = None) -> None:
        save_checkpoint(
            ckpt_dir,
            state_dict={f"actor.{k}": v for k, v in policy.actor.state_dict().items()},
            config=cfg,
            stage="rl",
            step=it,
            parent=stage3,
            metrics={"before": before, "after": after},
            trainer_state=job_trainer_state(optim, it, {"actor": actor.generator}, rng_env=env.get_rng_state()),
        )

    bar = tqdm(total=cfg.iterations, initial=start, desc="rl", dynamic_ncols=True, leave=False)
    batches = iter(collector)
    for it in range(start, cfg.iterations):
        t0 = time.perf_counter()
        batch = next(batches).reshape(-1)  # [B·G]: rows b·G … b·G+G−1 are scene b's group
        t1 = time.perf_counter()
        logs = train_on_batch(batch, loss_module, optim, ro, cfg)
        sample_s, score_s = ro.t_sample.take(), ro.t_score.take()
        logs.update(
            {
                "time/sample_s": sample_s,
                "time/score_s": score_s,
                "time/collect_s": t1 - t0,
                "time/update_s": time.perf_counter() - t1,
                "time/trajectories_per_s": b * g / max(time.perf_counter() - t0, 1e-9),
            }
        )
        logger.log(it + 1, **logs)
        bar.update(1)
        bar.set_postfix(reward=f"{logs['rollout/reward']:.3f}")
        if (it + 1) % cfg.ckpt_every == 0 and it + 1 < cfg.iterations:
            save(it + 1)
    bar.close()
    collector.shutdown()
    after, after_rows = evaluate(planner, evals)
    save(cfg.iterations, after)
    logger.log(
        cfg.iterations,
        **{f"eval/before_{k}": v for k, v in before["overall"].items()},
        **{f"eval/after_{k}": v for k, v in after["overall"].items()},
    )
    logger.close()
    per_scene = {
        "scene_id": [r["scene_id"] for r in after_rows],
        "seed": [r["seed"] for r in after_rows],
        "before": before_rows,
        "after": after_rows,
    }
    atomic_write_json(run_dir / "per_scene.json", per_scene)
    result = {"stage3": str(stage3), "split": cfg.eval_split, "count": after["count"], "before": before, "after": after}
    atomic_write_json(run_dir / "summary.json", result)
    text = result_tables(before, after)
    atomic_write_bytes(run_dir / "tables.md", text.encode())
    print(text)
    return result


def parse(argv: list[str] | None = None) -> RLConfig:
    """The job's config from a command line (``--preset NAME`` plus field overrides)."""
    return cli(PRESETS, argv, prog=PROG, description=__doc__.split("\n\n")[0])


def main(argv: list[str] | None = None) -> int:
    run(parse(argv))
    return 0
