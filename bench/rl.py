"""RL throughput: trajectories per second end to end (sample, score, update), new loop vs old loop.

::

    python bench/rl.py --stage3 runs/NAME/stage3 --data DATA --threads 2
    python bench/rl.py                      # untrained tiny Stage 2 + tiny HMEF on synthetic scenes

*new*: the TorchRL path of ``coworld-rl rl`` (SceneReplayEnv + ChainActor under a collector,
replay buffer, ChainGRPOLoss on flat rows) with the settings given here (default: the tiny
preset's ``RLConfig``). *old*: the loop before issue 10 (grouped sampling, a new ScoringContext per
iteration, all K steps recomputed in train mode, KL to the base every minibatch), with the old
defaults (B 32, G 8, K 10, kl 0.01, bc 0.1). Both run in one process on the same features; each
reports the median over ``--iters`` iterations after one warm-up, split into sample / score /
update seconds, and the ratio new/old. The 1-minute load average is printed (shared machine).
"""

from __future__ import annotations

import argparse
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
        scenes = load_scenes(args.data, "train", resolve_subset(args.data, "auto"))[:args.scenes_max]
    else:
        from coworld_rl.data import collate
        from coworld_rl.models.teachers import Teachers, TeachersConfig
        from coworld_rl.models.vlm import VLMConfig, build_vlm
        from coworld_rl.models.vlm_text import batch_prompts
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


def old_iteration(policy, loss_module, optim, feats_all, scenes, futures, b, g, mb, gen):
    """One iteration of the pre-issue-10 loop; returns (sample_s, score_s, update_s)."""
    from coworld_rl.rewards import ScoringContext, score
    from coworld_rl.rewards.shaping import RewardConfig, reward_parts
    from coworld_rl.rl.loss import group_advantages
    from coworld_rl.trainer import sum_losses

    t0 = time.perf_counter()
    idx = torch.randperm(len(scenes), generator=gen)[:b]
    feats = feats_all.index(idx)
    policy.actor.eval()
    traj, chain, lp = policy.sample(feats, g, gen)
    t1 = time.perf_counter()
    res = score(ScoringContext.from_scenes([scenes[i] for i in idx.tolist()]), traj.double())
    adv, keep = group_advantages(reward_parts(res, RewardConfig())["reward"])
    t2 = time.perf_counter()
    policy.actor.train()
    td = TensorDict({"chain": chain, "sample_log_prob": lp, "advantage": adv, "future": futures[idx],
                     "features": TensorDict(feats.tensors(), batch_size=[b])}, batch_size=[b])
    order = torch.randperm(b, generator=gen)
    for s in range(0, b, mb):
        out = loss_module(td[order[s:s + mb]])
        optim.zero_grad()
        sum_losses(dict(out.items())).backward()
        optim.step()
    policy.actor.eval()
    return t1 - t0, t2 - t1, time.perf_counter() - t2


def main(argv=None) -> int:
    from coworld_rl.rl.train import RLConfig, tiny

    d = tiny()  # the new loop's defaults are the tiny preset's
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--stage3", default="")
    ap.add_argument("--data", default="")
    ap.add_argument("--scenes-max", type=int, default=256, help="train scenes loaded (features cached once)")
    ap.add_argument("--scenes", type=int, default=d.scenes_per_iter, help="B (new loop)")
    ap.add_argument("--group", type=int, default=d.group_size, help="G (new loop)")
    ap.add_argument("--minibatch-scenes", type=int, default=d.minibatch_scenes)
    ap.add_argument("--train-steps", type=int, default=d.grpo.train_steps)
    ap.add_argument("--kl", type=float, default=d.grpo.kl_coef)
    ap.add_argument("--bc", type=float, default=d.grpo.bc_coef)
    ap.add_argument("--noise", type=float, default=d.sde.noise_level)
    ap.add_argument("--iters", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--skip-old", action="store_true")
    ap.add_argument("--out", default="")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)

    from coworld_rl.envs.replay import SceneReplayEnv
    from coworld_rl.rl.loss import ChainGRPOLoss
    from coworld_rl.rl.policy import ChainActor, FlowSDEPolicy, SDEConfig, make_collector
    from coworld_rl.rl.train import _Timed, update, group_advantages
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import SamplerWithoutReplacement

    planner, scenes, feats = build(args)
    futures = torch.stack([torch.from_numpy(s.future) for s in scenes]).float()
    result = {"load_avg_1min": os.getloadavg()[0], "threads": args.threads, "stage3": args.stage3 or "synthetic"}

    # ---- new loop
    policy = FlowSDEPolicy(planner, SDEConfig(steps=planner.steps, noise_level=args.noise))
    policy.actor.eval()
    loss = ChainGRPOLoss(policy, 0.2, args.kl, args.bc, 0.8, args.train_steps)
    optim = torch.optim.AdamW(policy.actor.parameters(), lr=1e-5)
    b, g = min(args.scenes, len(scenes)), args.group
    env = SceneReplayEnv(scenes, g, b, features=feats.tensors(), seed=0)
    actor = ChainActor(policy, torch.Generator().manual_seed(0))
    ts, tc = _Timed(), _Timed()
    actor.forward, env._step = ts.wrap(actor.forward), tc.wrap(env._step)
    collector = make_collector(env, actor, frames_per_batch=b * g, total_frames=-1, reset_at_each_iter=True)
    mb = min(args.minibatch_scenes, b) * g
    rb = TensorDictReplayBuffer(storage=LazyTensorStorage(b * g), sampler=SamplerWithoutReplacement(), batch_size=mb)
    cfg = RLConfig(scenes_per_iter=b, group_size=g, minibatch_scenes=args.minibatch_scenes)
    it = iter(collector)
    rows = []
    for i in range(args.iters + 1):
        t0 = time.perf_counter()
        batch = next(it).reshape(-1)
        t1 = time.perf_counter()
        adv, keep = group_advantages(batch["next", "reward"].reshape(b, g))
        data = batch.select("chain", "action_log_prob", "scene_index", "features")
        data["advantage"], data["future"] = adv.reshape(-1), futures[batch["scene_index"]]
        rb.empty()
        rb.extend(data)
        update(loss, optim, rb, b * g, mb, cfg)
        t2 = time.perf_counter()
        s, c = ts.take(), tc.take()
        if i:
            rows.append({"sample_s": s, "score_s": c, "update_s": t2 - t1, "other_s": (t1 - t0) - s - c, "total_s": t2 - t0})
    collector.shutdown()
    med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
    result["new"] = {"B": b, "G": g, "K": policy.steps, "train_steps": args.train_steps or policy.steps, "kl": args.kl,
                     "bc": args.bc, **med, "traj_per_s": b * g / med["total_s"]}
    print(f"new: B={b} G={g} K'={args.train_steps or policy.steps}: {result['new']['traj_per_s']:.0f} traj/s "
          f"(sample {med['sample_s']:.2f} s, score {med['score_s']:.2f} s, update {med['update_s']:.2f} s, "
          f"collector overhead {med['other_s']:.2f} s)", file=sys.stderr)

    # ---- old loop (same planner weights, fresh optimiser)
    if not args.skip_old:
        from coworld_rl.models import hmef as H

        old_planner = H.HMEFPlanner(__import__("copy").deepcopy(planner.hmef), None, None, steps=planner.steps)
        opol = FlowSDEPolicy(old_planner, SDEConfig(steps=planner.steps, noise_level=0.3))
        oloss = ChainGRPOLoss(opol, 0.2, 0.01, 0.1, 0.8)
        oopt = torch.optim.AdamW(opol.actor.parameters(), lr=1e-5)
        gen = torch.Generator().manual_seed(0)
        ob = min(32, len(scenes))
        times = [old_iteration(opol, oloss, oopt, feats, scenes, futures, ob, 8, 16, gen) for _ in range(args.iters + 1)][1:]
        med_o = {k: statistics.median(t[i] for t in times) for i, k in enumerate(("sample_s", "score_s", "update_s"))}
        tot = sum(med_o.values())
        result["old"] = {"B": ob, "G": 8, "K": opol.steps, **med_o, "total_s": tot, "traj_per_s": ob * 8 / tot}
        result["ratio_new_over_old"] = result["new"]["traj_per_s"] / result["old"]["traj_per_s"]
        print(f"old: B={ob} G=8 K=10: {result['old']['traj_per_s']:.0f} traj/s (sample {med_o['sample_s']:.2f} s, "
              f"score {med_o['score_s']:.2f} s, update {med_o['update_s']:.2f} s); new/old = "
              f"{result['ratio_new_over_old']:.2f}x", file=sys.stderr)
    print(json.dumps(result, indent=2))
    if args.out:
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
