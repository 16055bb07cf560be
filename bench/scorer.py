"""Scorer throughput: candidates scored per second, batched torch scorer vs the per-candidate loop.

    python bench/scorer.py [--data DIR] [--scenes 8] [--groups 1 16 256 4096] [--threads 2]

Scenes: the test split of ``--data`` (challenging subset when the manifest has one), else
synthetic scenes; the metric cache is computed where missing. Candidates are the expert future
plus seeded noise. The batched scorer reuses one prepared :class:`ScoringContext` (its build time
is printed separately); the loop (``coworld_rl.rewards.loop_reference``) scores ``--loop-cap``
candidates per scene at each G and its rate is per candidate, so the ratio compares like for like.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def load(args) -> list:
    from coworld_rl.rewards import metric_cache

    if args.data:
        from coworld_rl.data import load_scenes, read_manifest

        subset = "challenging" if read_manifest(args.data).get("challenging") else "all"
        scenes = load_scenes(args.data, "test", subset=subset, limit=args.scenes)
        print(f"scenes: {len(scenes)} from {args.data} (test, {subset})")
    else:
        from coworld_rl.testing import synthetic_scenes

        scenes = synthetic_scenes(args.scenes, seed=0, split="test")
        print(f"scenes: {len(scenes)} synthetic")
    missing = [i for i, s in enumerate(scenes) if np.isnan(s.reference_progress)]
    if missing:
        fixed = metric_cache([scenes[i] for i in missing])
        for i, s in zip(missing, fixed):
            scenes[i] = s
    return scenes


def candidates(scenes, g: int, seed: int = 0) -> np.ndarray:
    """(B, G, T, 3): the expert future, scaled in speed and perturbed laterally."""
    rng = np.random.default_rng(seed)
    fut = np.stack([s.future for s in scenes]).astype(np.float64)[:, None]
    scale = rng.uniform(0.6, 1.2, (len(scenes), g, 1, 1))
    noise = rng.normal(0, 0.4, (len(scenes), g, fut.shape[2], 3)) * np.linspace(0.1, 1.0, fut.shape[2])[:, None]
    noise[..., 2] *= 0.05
    out = fut * np.concatenate([scale, scale, np.ones_like(scale)], -1) + noise
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="data directory (test split); synthetic scenes when omitted")
    p.add_argument("--scenes", type=int, default=8, help="scenes (B)")
    p.add_argument("--groups", type=int, nargs="+", default=[1, 16, 256, 4096], help="candidates per scene (G)")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: on a shared 2-core box, 2 threads are slower)")
    p.add_argument("--loop-cap", type=int, default=4, help="candidates per scene the loop scores at each G")
    p.add_argument("--repeats", type=int, default=2, help="timed repeats of the batched scorer (best kept)")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    from coworld_rl.rewards import ScoringContext, score
    from coworld_rl.rewards.loop_reference import score_loop

    scenes = load(args)
    t0 = time.perf_counter()
    ctx = ScoringContext.from_scenes(scenes)
    t_ctx = time.perf_counter() - t0
    print(f"ScoringContext.from_scenes: {t_ctx * 1000:.0f} ms for {len(scenes)} scenes; torch threads {args.threads}")
    score(ctx, torch.as_tensor(candidates(scenes, 2)))  # warm-up (filter matrices, human metrics)
    rows = []
    for g in args.groups:
        traj = torch.as_tensor(candidates(scenes, g, seed=g))
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            res = score(ctx, traj)
            best = min(best, time.perf_counter() - t0)
        n = len(scenes) * g
        gl = min(g, args.loop_cap)
        t0 = time.perf_counter()
        loop = score_loop(scenes, traj[:, :gl].numpy())
        t_loop = (time.perf_counter() - t0) / (len(scenes) * gl)
        diff = float(np.abs(res["pdms"][:, :gl].numpy() - loop["pdms"]).max())
        rows.append((g, n, n / best, 1.0 / t_loop, diff, float(res["pdms"].mean())))
    print(f"\n| G | candidates | batched cand/s | loop cand/s | ratio | max |PDMS diff| | mean PDMS |")
    print("|---:|---:|---:|---:|---:|---:|---:|")
    for g, n, fast, slow, diff, mean in rows:
        print(f"| {g} | {n} | {fast:,.0f} | {slow:,.1f} | {fast / slow:,.0f}x | {diff:.1e} | {mean:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
