"""``coworld-rl rl``: open-loop RL fine-tuning of the HMEF denoising chain (NAVSIM-style GRPO).

One iteration::

    scenes (B) from the train split -> frozen features (cached once for the whole split)
    G SDE chains per scene (FlowSDEPolicy.sample)      -> trajectories (B, G, T, 3), log p (B, G, K)
    PDMS-shaped reward of each trajectory (scorer)    -> r (B, G)
    group-relative advantages                          -> A (B, G); flat groups dropped
    inner epochs over minibatches of scenes: ChainGRPOLoss (clipped per-step ratio + KL to the
    frozen base + BC), AdamW on the actor only

Before the first and after the last iteration the deterministic planner (ODE, fixed per-scene
noise) is scored on the test split: the "w/o RL" and "w/ RL" rows of one run, written to
``OUT/rl/{summary.json, tables.md}``. ``OUT/rl/checkpoint`` (stage "rl", parent = the Stage 3
checkpoint) is written atomically every ``ckpt_every`` iterations; a killed run resumes there.
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from coworld_rl.checkpoint import find_checkpoint, load_checkpoint, save_checkpoint, to_jsonable
from coworld_rl.config import cli, seed_everything
from coworld_rl.data import SUBSETS, atomic_write_bytes, atomic_write_json, load_scenes, resolve_subset
from coworld_rl.rewards.shaping import RewardConfig, reward_parts
from coworld_rl.rl.loss import ChainGRPOLoss, group_advantages
from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig
from coworld_rl.runlog import MetricsLogger
from coworld_rl.trainer import sum_losses


@dataclass
class GRPOConfig:
    """The clipped chain objective."""

    clip_epsilon: float = 0.2
    """PPO clip on the per-step ratio of the summed 24-dim log-density."""
    kl_coef: float = 0.01
    """β of the closed-form KL between the actor's and the frozen base's step Gaussians."""
    bc_coef: float = 0.1
    """λ_BC of the Stage 3 loss on the ground truth."""
    gamma_denoise: float = 0.8
    """Advantage discount towards early denoising steps, γ^{K−1−k}."""
    std_floor: float = 0.05
    """Floor of the group reward std in the advantage."""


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
    iterations: int = 40
    """RL iterations (sample → score → update)."""
    scenes_per_iter: int = 32
    """Scenes per iteration (B)."""
    group_size: int = 8
    """Samples per scene (G)."""
    inner_epochs: int = 1
    """Passes over one iteration's samples."""
    minibatch_scenes: int = 16
    """Scenes per gradient step (all their G chains and K steps together)."""
    lr: float = 1e-4
    """AdamW learning rate of the actor."""
    grad_clip: float = 1.0
    """Gradient-norm clip."""
    sde: SDEConfig = field(default_factory=SDEConfig)
    grpo: GRPOConfig = field(default_factory=GRPOConfig)
    reward: RewardConfig = field(default_factory=RewardConfig)
    eval_limit: int = 0
    """Score at most this many test scenes in the w/o / w/ RL evaluation (0 = all)."""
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
        if self.group_size < 2:
            raise ValueError(f"RLConfig.group_size must be >= 2 for group-relative advantages, got {self.group_size}")
        if self.subset not in SUBSETS:
            raise ValueError(f"RLConfig.subset must be one of {SUBSETS}, got {self.subset!r}")


def tiny() -> RLConfig:
    return RLConfig()


def full() -> RLConfig:
    return RLConfig(stage3=Path("runs/full/stage3"), data=Path("data/full"), out=Path("runs/full"), iterations=500,
                    scenes_per_iter=64, group_size=16, device="cuda", threads=0)


PRESETS = {"tiny": tiny, "full": full}


# ----------------------------------------------------------------------------------- pieces
def evaluate(planner, scenes, batch_size: int = 64) -> dict:
    """Deterministic-planner summary (``summary.json`` shape) on ``scenes``."""
    from coworld_rl.eval.evaluate import score_planner, summarize

    was = planner.training
    planner.eval()
    rows = score_planner(planner, scenes, batch_size, progress=False)
    planner.train(was)
    summary, extras = summarize(rows, "hmef", scenes[0].split)
    summary["overall"].update(extras["overall"])
    return summary


def sample_and_score(policy: FlowSDEPolicy, feats, scenes, cfg: RLConfig, generator: torch.Generator):
    """Sample G chains for each scene and score them: returns the rollout TensorDict and logs."""
    from coworld_rl.rewards import ScoringContext, score

    traj, chain, log_prob = policy.sample(feats, cfg.group_size, generator)
    res = score(ScoringContext.from_scenes(scenes), traj.double())
    parts = reward_parts(res, cfg.reward)
    adv, keep = group_advantages(parts["reward"], cfg.grpo.std_floor)
    future = torch.from_numpy(np.stack([s.future for s in scenes])).float()
    td = TensorDict({"chain": chain, "sample_log_prob": log_prob, "advantage": adv, "future": future,
                     "features": TensorDict(feats.tensors(), batch_size=[len(scenes)])}, batch_size=[len(scenes)])
    spread = (traj[:, :, -1, :2] - traj[:, :, -1, :2].mean(1, keepdim=True)).norm(dim=-1).mean()
    logs = {f"rollout/{k}": float(v.mean()) for k, v in parts.items()}
    logs["rollout/reward_best_of_g"] = float(parts["reward"].max(1).values.mean())
    logs["rollout/groups_kept"] = float(keep.float().mean())
    logs["rollout/endpoint_spread_m"] = float(spread)
    return td[keep], logs


def update(loss_module: ChainGRPOLoss, optim: torch.optim.Optimizer, td: TensorDict, cfg: RLConfig,
           generator: torch.Generator) -> dict[str, float]:
    """Inner epochs of minibatch updates; returns the mean of every logged loss entry."""
    sums: dict[str, list[float]] = {}
    params = [p for p in loss_module.policy.actor.parameters() if p.requires_grad]
    for _ in range(cfg.inner_epochs):
        order = torch.randperm(td.batch_size[0], generator=generator)
        for start in range(0, len(order), cfg.minibatch_scenes):
            out = loss_module(td[order[start:start + cfg.minibatch_scenes]])
            loss = sum_losses(dict(out.items()))
            optim.zero_grad(set_to_none=True)
            loss.backward()
            gn = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
            optim.step()
            for k, v in out.items():
                sums.setdefault(k, []).append(float(v.detach()))
            sums.setdefault("grad_norm", []).append(float(gn))
    return {f"train/{k}": sum(v) / len(v) for k, v in sums.items()}


def result_tables(before: dict, after: dict) -> str:
    from coworld_rl.eval.tables import table1, table2

    rows = [("HMEF w/o RL", before["overall"]), ("HMEF w/ RL", after["overall"])]
    return ("## Table 1 layout (PDMS)\n\n" + table1(rows) + "\n\n## Table 2 layout (EPDMS)\n\n" + table2(rows) + "\n")


# ----------------------------------------------------------------------------------- the loop
def run(cfg: RLConfig) -> dict:
    from coworld_rl.models.hmef import compute_features_for
    from coworld_rl.models.hmef import load_planner as load_stage3

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    seed_everything(cfg.seed)
    run_dir = Path(cfg.out) / "rl"
    ckpt_dir = run_dir / "checkpoint"
    stage3 = find_checkpoint(cfg.stage3).resolve()
    planner = load_stage3(stage3, cfg.device)
    policy = FlowSDEPolicy(planner, cfg.sde).to(cfg.device)
    loss_module = ChainGRPOLoss(policy, cfg.grpo.clip_epsilon, cfg.grpo.kl_coef, cfg.grpo.bc_coef, cfg.grpo.gamma_denoise)
    policy.actor.train().requires_grad_(True)
    optim = torch.optim.AdamW([p for p in policy.actor.parameters() if p.requires_grad], lr=cfg.lr, weight_decay=0.0)

    subset = resolve_subset(cfg.data, cfg.subset)
    train = load_scenes(cfg.data, "train", subset, limit=cfg.train_limit or None)
    test = load_scenes(cfg.data, "test", subset, limit=cfg.eval_limit or None)
    if not train or not test:
        raise SystemExit(f"rl: {cfg.data} has {len(train)} train and {len(test)} test scenes in subset {subset!r}")
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.json").write_text(json.dumps(to_jsonable(cfg), indent=2, sort_keys=True) + "\n")

    start, before = 0, None
    if (ckpt_dir / "trainer.pt").is_file():
        ck = load_checkpoint(ckpt_dir, stage="rl")
        policy.actor.load_state_dict({k[len("actor."):]: v for k, v in ck.state_dict.items() if k.startswith("actor.")})
        state = ck.trainer_state()
        optim.load_state_dict(state["optim"])
        start = int(state["iteration"])
        before = ck.meta["metrics"].get("before")
        print(f"rl: resuming {ckpt_dir} at iteration {start}", file=sys.stderr)
    if before is None:
        before = evaluate(planner, test)
    feats_all = compute_features_for(train, planner.vlm, planner.teachers, cfg.feature_batch, cfg.device, "rl features")
    logger = MetricsLogger(run_dir, resume_step=start if start else None)
    gen = torch.Generator().manual_seed(cfg.seed * 7919 + start)
    rng = np.random.default_rng(cfg.seed * 104729 + start)

    def save(it: int, after: dict | None = None) -> None:
        save_checkpoint(ckpt_dir, state_dict={f"actor.{k}": v for k, v in policy.actor.state_dict().items()},
                        config=cfg, stage="rl", step=it, parent=stage3,
                        metrics={"before": before, "after": after},
                        trainer_state={"optim": optim.state_dict(), "iteration": torch.tensor(it)})

    bar = tqdm(total=cfg.iterations, initial=start, desc="rl", dynamic_ncols=True, leave=False)
    for it in range(start, cfg.iterations):
        t0 = time.time()
        idx = rng.choice(len(train), size=min(cfg.scenes_per_iter, len(train)), replace=False)
        scenes = [train[i] for i in idx]
        feats = feats_all.index(torch.as_tensor(idx)).to(cfg.device)
        policy.actor.eval()  # no dropout while sampling: the stored log-probs must be reproducible
        td, logs = sample_and_score(policy, feats, scenes, cfg, gen)
        t1 = time.time()
        policy.actor.train()
        if td.batch_size[0] > 0:
            logs.update(update(loss_module, optim, td, cfg, gen))
        logs["time/sample_score_s"], logs["time/update_s"] = t1 - t0, time.time() - t1
        logger.log(it + 1, **logs)
        bar.update(1)
        bar.set_postfix(reward=f"{logs['rollout/reward']:.3f}")
        if (it + 1) % cfg.ckpt_every == 0 and it + 1 < cfg.iterations:
            save(it + 1)
    bar.close()
    after = evaluate(planner, test)
    save(cfg.iterations, after)
    logger.log(cfg.iterations, **{f"eval/before_{k}": v for k, v in before["overall"].items()},
               **{f"eval/after_{k}": v for k, v in after["overall"].items()})
    logger.close()
    result = {"stage3": str(stage3), "count": after["count"], "before": before, "after": after}
    atomic_write_json(run_dir / "summary.json", result)
    text = result_tables(before, after)
    atomic_write_bytes(run_dir / "tables.md", text.encode())
    print(text)
    return result


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    mode = "open-loop"
    for i, a in enumerate(args):  # --mode open-loop|closed-loop (closed loop: coworld_rl/rl/closed_loop.py)
        if a == "--mode" and i + 1 < len(args) or a.startswith("--mode="):
            mode = args[i + 1] if a == "--mode" else a.split("=", 1)[1]
            del args[i:i + (2 if a == "--mode" else 1)]
            break
    if mode == "closed-loop":
        from coworld_rl.rl.closed_loop import main as closed_loop_main

        return closed_loop_main(args)
    if mode != "open-loop":
        raise SystemExit(f"coworld-rl rl: --mode must be 'open-loop' or 'closed-loop', got {mode!r}")
    argv = args
    cfg = cli(PRESETS, argv, prog="coworld-rl rl", description=__doc__.split("\n\n")[0])
    run(cfg)
    return 0
