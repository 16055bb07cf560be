"""RL throughput: trajectories per second end to end (sample, score, update), new loop vs old loop.

::

    python bench/rl.py --stage3 runs/NAME/stage3 --data DATA --threads 1
    python bench/rl.py --stage3 ... --data ... --train-steps 0 3 1 --threads 1 2
    python bench/rl.py                      # untrained tiny Stage 2 + tiny HMEF on synthetic scenes

*new*: one iteration of ``coworld-rl rl grpo`` itself (:func:`coworld_rl.rl.grpo.make_rollouts` and
:func:`~coworld_rl.rl.grpo.train_on_batch`: SceneReplayEnv + ChainActor under a TorchRL collector,
replay buffer, ChainGRPOLoss on flat rows) with the tiny preset's ``RLConfig`` unless overridden;
one variant per ``--train-steps`` K′ (0 = all K; K′ < K changes the objective, DPPO) and per
``--threads`` value. *old*: the loop before issue 10 (grouped sampling, a new ScoringContext per
iteration, all K steps recomputed in train mode, KL to the base every minibatch) with its old
defaults (B 32, G 8, K 10, kl 0.01, bc 0.1), once per thread count.

The machine is shared, so the loops are **interleaved**: after one warm-up iteration each, every
round runs one iteration of every loop (in a rotating order), and each loop reports the median
over ``--iters`` rounds of its wall seconds split into sample / score / update (+ collector
overhead), its process CPU seconds, and trajectories/s from both. Ratios are against the old loop
at the same thread count. The load average before and after is recorded.
"""

from __future__ import annotations

import argparse
import copy
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict import TensorDict


def build(args):
    """``(planner, train scenes, features)``: a Stage 3 checkpoint on real data, or untrained tiny
    models on synthetic scenes."""
    from coworld_rl.models import hmef as H

    if args.stage3:
        from coworld_rl.data import load_scenes, resolve_subset

        planner = H.load_planner(args.stage3, "cpu")
        scenes = load_scenes(args.data, "train", resolve_subset(args.data, "auto"))[: args.scenes_max]
    else:
        from coworld_rl.data import collate
        from coworld_rl.models.teachers import Teachers, TeachersConfig
        from coworld_rl.models.vlm import VLMConfig, batch_prompts, build_vlm
        from coworld_rl.rewards import metric_cache
        from coworld_rl.testing import synthetic_scenes

        scenes = metric_cache(synthetic_scenes(64, seed=7))
        batch = collate(scenes[:8])
        vlm, teachers = build_vlm(VLMConfig(), batch_prompts(batch)).eval(), Teachers(TeachersConfig()).eval()
        feats = H.compute_features(vlm, teachers, batch)
        model = H.HMEF(H.tiny(), H.input_dims(feats))
        model.normalizer.fit(batch.future)
        with torch.no_grad():  # adaLN-Zero starts as identity: perturb so the network does work
            for p in model.parameters():
                p.add_(torch.randn_like(p) * 0.02)
        planner = H.HMEFPlanner(model, vlm, teachers)
    feats = H.compute_features_for(scenes, planner.vlm, planner.teachers, 32, "cpu", "bench features")
    return planner, scenes, feats


def _copy_planner(planner):
    """A planner with its own copy of the HMEF weights (each loop trains its own)."""
    from coworld_rl.models import hmef as H

    return H.HMEFPlanner(copy.deepcopy(planner.hmef), None, None, steps=planner.steps)


class NewLoop:
    """One iteration of ``coworld-rl rl`` (the TorchRL path) per call."""

    def __init__(self, planner, scenes, feats, cfg, threads: int):
        from coworld_rl.rl.grpo import make_learner, make_rollouts
        from coworld_rl.rl.policy import FlowSDEPolicy

        self.cfg, self.threads = cfg, threads
        self.policy = FlowSDEPolicy(_copy_planner(planner), cfg.sde)
        self.policy.actor.eval().requires_grad_(True)
        self.loss, self.optim = make_learner(self.policy, cfg)
        self.ro = make_rollouts(self.policy, scenes, feats, cfg)
        self.batches = iter(self.ro.collector)
        self.rows = self.ro.scenes * self.ro.group
        k = self.policy.steps
        kp = cfg.grpo.train_steps if 0 < cfg.grpo.train_steps < k else k
        self.name = f"new K'={kp} threads={threads}"
        self.info = {
            "B": self.ro.scenes,
            "G": self.ro.group,
            "K": k,
            "train_steps": kp,
            "kl": cfg.grpo.kl_coef,
            "bc": cfg.grpo.bc_coef,
            "minibatch_scenes": cfg.minibatch_scenes,
            "threads": threads,
        }

    def __call__(self) -> dict:
        from coworld_rl.rl.grpo import train_on_batch

        t0 = time.perf_counter()
        batch = next(self.batches).reshape(-1)
        t1 = time.perf_counter()
        logs = train_on_batch(batch, self.loss, self.optim, self.ro, self.cfg)
        t2 = time.perf_counter()
        s, c = self.ro.t_sample.take(), self.ro.t_score.take()
        return {
            "sample_s": s,
            "score_s": c,
            "update_s": t2 - t1,
            "other_s": (t1 - t0) - s - c,
            "total_s": t2 - t0,
            "first_ratio_dev_max": logs.get("first/ratio_dev_max", float("nan")),
        }

    def close(self) -> None:
        self.ro.collector.shutdown()


class OldLoop:
    """One iteration of the pre-issue-10 loop per call (B 32, G 8, kl 0.01, bc 0.1, all K, train mode)."""

    def __init__(self, planner, scenes, feats, futures, threads: int):
        from coworld_rl.rl.loss import ChainGRPOLoss
        from coworld_rl.rl.policy import FlowSDEPolicy, SDEConfig

        self.policy = FlowSDEPolicy(_copy_planner(planner), SDEConfig(steps=planner.steps, noise_level=0.3))
        self.loss = ChainGRPOLoss(self.policy, 0.2, 0.01, 0.1, 0.8)
        self.optim = torch.optim.AdamW(self.policy.actor.parameters(), lr=1e-5)
        self.gen = torch.Generator().manual_seed(0)
        self.scenes, self.feats, self.futures, self.threads = scenes, feats, futures, threads
        self.b, self.g, self.mb = min(32, len(scenes)), 8, 16
        self.rows = self.b * self.g
        self.name = f"old threads={threads}"
        self.info = {
            "B": self.b,
            "G": self.g,
            "K": self.policy.steps,
            "train_steps": self.policy.steps,
            "kl": 0.01,
            "bc": 0.1,
            "minibatch_scenes": self.mb,
            "threads": threads,
        }

    def __call__(self) -> dict:
        from coworld_rl.rewards import ScoringContext, score
        from coworld_rl.rewards.shaping import RewardConfig, reward_parts
        from coworld_rl.rl.loss import group_advantages
        from coworld_rl.trainer import sum_losses

        policy, b, g = self.policy, self.b, self.g
        t0 = time.perf_counter()
        idx = torch.randperm(len(self.scenes), generator=self.gen)[:b]
        feats = self.feats.index(idx)
        policy.actor.eval()
        traj, chain, lp = policy.sample(feats, g, self.gen)
        t1 = time.perf_counter()
        res = score(ScoringContext.from_scenes([self.scenes[i] for i in idx.tolist()]), traj.double())
        adv, keep = group_advantages(reward_parts(res, RewardConfig())["reward"])
        t2 = time.perf_counter()
        policy.actor.train()
        td = TensorDict(
            {
                "chain": chain,
                "sample_log_prob": lp,
                "advantage": adv,
                "future": self.futures[idx],
                "features": TensorDict(feats.tensors(), batch_size=[b]),
            },
            batch_size=[b],
        )
        order = torch.randperm(b, generator=self.gen)
        for s in range(0, b, self.mb):
            out = self.loss(td[order[s : s + self.mb]])
            self.optim.zero_grad()
            sum_losses(dict(out.items())).backward()
            self.optim.step()
        policy.actor.eval()
        t3 = time.perf_counter()
        return {"sample_s": t1 - t0, "score_s": t2 - t1, "update_s": t3 - t2, "other_s": 0.0, "total_s": t3 - t0}

    def close(self) -> None:
        pass


def timed(loop) -> dict:
    """One iteration at the loop's thread count, with its process CPU seconds."""
    torch.set_num_threads(loop.threads)
    c0 = time.process_time()
    row = loop()
    row["cpu_s"] = time.process_time() - c0
    return row


def summarize(loop, rows: list[dict]) -> dict:
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    return {
        **loop.info,
        **med,
        "traj_per_s": loop.rows / med["total_s"],
        "traj_per_cpu_s": loop.rows / med["cpu_s"],
        "total_s_all": [r["total_s"] for r in rows],
    }


def main(argv=None) -> int:
    from coworld_rl.rl.grpo import GRPOConfig, tiny

    d = tiny()  # the new loop's defaults are the tiny preset's
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage3", default="")
    ap.add_argument("--data", default="")
    ap.add_argument("--scenes-max", type=int, default=256, help="train scenes loaded (features cached once)")
    ap.add_argument("--scenes", type=int, default=d.scenes_per_iter, help="B (new loop)")
    ap.add_argument("--group", type=int, default=d.group_size, help="G (new loop)")
    ap.add_argument("--minibatch-scenes", type=int, default=d.minibatch_scenes)
    ap.add_argument(
        "--train-steps",
        type=int,
        nargs="+",
        default=[d.grpo.train_steps],
        help="K' of each new-loop variant (0 = all K)",
    )
    ap.add_argument("--kl", type=float, default=d.grpo.kl_coef)
    ap.add_argument("--bc", type=float, default=d.grpo.bc_coef)
    ap.add_argument("--noise", type=float, default=d.sde.noise_level)
    ap.add_argument("--iters", type=int, default=3, help="interleaved rounds after one warm-up iteration per loop")
    ap.add_argument("--threads", type=int, nargs="+", default=[1])
    ap.add_argument("--skip-old", action="store_true")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads[0])

    from coworld_rl.rl.policy import SDEConfig

    planner, scenes, feats = build(args)
    futures = torch.stack([torch.from_numpy(s.future) for s in scenes]).float()
    result = {"load_avg_before": list(os.getloadavg()), "stage3": args.stage3 or "synthetic", "iters": args.iters}

    loops = []
    for th in args.threads:
        for kp in args.train_steps:
            cfg = copy.deepcopy(d)
            cfg.scenes_per_iter, cfg.group_size, cfg.minibatch_scenes = args.scenes, args.group, args.minibatch_scenes
            cfg.sde = SDEConfig(steps=planner.steps, noise_level=args.noise)
            cfg.grpo = GRPOConfig(**{**vars(d.grpo), "kl_coef": args.kl, "bc_coef": args.bc, "train_steps": kp})
            loops.append(NewLoop(planner, scenes, feats, cfg, th))
        if not args.skip_old:
            loops.append(OldLoop(planner, scenes, feats, futures, th))
    for loop in loops:  # warm-up
        timed(loop)
    rows = {loop.name: [] for loop in loops}
    for r in range(args.iters):
        for j in range(len(loops)):
            loop = loops[(r + j) % len(loops)]
            rows[loop.name].append(timed(loop))
            print(f"round {r + 1}/{args.iters} {loop.name}: {rows[loop.name][-1]['total_s']:.2f} s", file=sys.stderr)
    for loop in loops:
        loop.close()
    result["load_avg_after"] = list(os.getloadavg())
    result["loops"] = {loop.name: summarize(loop, rows[loop.name]) for loop in loops}
    for loop in loops:
        s = result["loops"][loop.name]
        old = result["loops"].get(f"old threads={loop.threads}")
        if old is not None and loop.name != f"old threads={loop.threads}":
            s["ratio_over_old"] = s["traj_per_s"] / old["traj_per_s"]
            s["ratio_over_old_cpu"] = s["traj_per_cpu_s"] / old["traj_per_cpu_s"]
        ratio = (
            f"; vs old {s['ratio_over_old']:.2f}x (CPU {s['ratio_over_old_cpu']:.2f}x)" if "ratio_over_old" in s else ""
        )
        print(
            f"{loop.name}: B={s['B']} G={s['G']} {s['traj_per_s']:.0f} traj/s wall, {s['traj_per_cpu_s']:.0f} per "
            f"CPU-s "
            f"(sample {s['sample_s']:.2f} s, score {s['score_s']:.2f} s, update {s['update_s']:.2f} s, "
            f"other {s['other_s']:.2f} s){ratio}",
            file=sys.stderr,
        )
    print(f"load average before {result['load_avg_before']}, after {result['load_avg_after']}", file=sys.stderr)
    print(json.dumps(result, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
