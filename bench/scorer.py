"""Scorer throughput: the per-candidate loop, the float64 reference path and the fast path, side by side.

    python bench/scorer.py [--data DIR] [--scenes 8] [--groups 4 64 256 4096] [--threads 1 2]
                           [--device cpu|cuda] [--loop-cap 1] [--check-float32 G] [--check-reference G]

Scenes: the test split of ``--data`` (challenging subset when the manifest has one), else
synthetic scenes; the metric cache is computed where missing. Candidates are the expert future
plus seeded noise. Both batched paths reuse one prepared :class:`ScoringContext` (its build time
is printed separately). The reference path is ``score(..., reference=True)``: NAVSIM's
step-by-step tracker loop and the full per-state contact test, float64, default chunks; the fast
path is ``score(..., fast=True)`` (fused tracker loop, windowed contact test, larger chunks).
Rates are candidates per wall-clock second (best and median of ``--repeats`` calls) and per CPU
second (process time over all threads and over the ``--workers`` processes: steadier than wall
time on a shared machine; ``/proc/loadavg`` is printed with each table), one table per
``--threads`` value. The loop (``coworld_rl.rewards.loop_reference``) scores
``--loop-cap`` candidates per scene (0: skip it). The ``same`` column and the ``flips`` line compare
the fast path with the reference path on every sub-metric (pass/fail values exactly, EP / PDMS /
EPDMS to 1e-9). ``--check-float32 G`` scores the whole test split with G candidates per scene with
the simulation in float32 and float64 and counts flipped sub-metrics (why ``FAST`` keeps float64);
``--check-reference G`` does the same for the fast path against the reference path.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
import torch

PASS_FAIL = ("nc", "dac", "ddc", "ttc", "ttc_v2", "comfort", "lk", "hc", "ec")


def load(args, limit: int | None) -> list:
    from coworld_rl.rewards import metric_cache

    if args.data:
        from coworld_rl.data import load_scenes, read_manifest

        subset = "challenging" if read_manifest(args.data).get("challenging") else "all"
        scenes = load_scenes(args.data, "test", subset=subset, limit=limit)
        print(f"scenes: {len(scenes)} from {args.data} (test, {subset})")
    else:
        from coworld_rl.testing import synthetic_scenes

        scenes = synthetic_scenes(limit or 8, seed=0, split="test")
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


def differences(a, b, keys=None) -> int:
    """Number of (candidate, sub-metric) values that differ between two results (EP-type values
    compared to 1e-9)."""
    keys = keys or (*PASS_FAIL, "ep", "ep_v2", "pdms", "epdms")
    n = 0
    for k in keys:
        x, y = a[k].cpu(), b[k].cpu()
        n += int((x != y).sum()) if k in PASS_FAIL else int(((x - y).abs() > 1e-9).sum())
    return n


def cpu_time() -> float:
    """CPU seconds of this process and of the scorer's worker processes (``FAST["workers"]``),
    which ``time.process_time`` alone would leave out (Linux ``/proc``; this process only elsewhere)."""
    from coworld_rl.rewards.pool import worker_pids

    total = time.process_time()
    for pid in worker_pids():
        try:
            fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime
    return total


def timed(fn, repeats: int, device: str) -> tuple[float, float, float, object]:
    """Best wall, best CPU (all processes) and median wall seconds over ``repeats`` calls, and the
    last result."""
    walls, cpus = [], []
    res = None
    for _ in range(repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        c0, t0 = cpu_time(), time.perf_counter()
        res = fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize()
        walls.append(time.perf_counter() - t0)
        cpus.append(cpu_time() - c0)
    return min(walls), min(cpus), float(np.median(walls)), res


def check_reference(args) -> None:
    """Fast vs reference path on the whole test split, ``args.check_reference`` candidates per scene."""
    from coworld_rl.rewards import ScoringContext, score

    scenes = load(args, None)
    flips, n, worst = 0, 0, 0.0
    for start in range(0, len(scenes), 64):
        chunk = scenes[start : start + 64]
        ctx = ScoringContext.from_scenes(chunk, device=args.device)
        traj = torch.as_tensor(candidates(chunk, args.check_reference, seed=start))
        a, b = score(ctx, traj, reference=True), score(ctx, traj, fast=True)
        flips += differences(a, b)
        worst = max(worst, max(float((a[k] - b[k]).abs().max()) for k in a))
        n += a["pdms"].numel()
    print(
        f"flips: fast vs reference path on {len(scenes)} scenes x {args.check_reference} candidates ({n}): "
        f"{flips} of {n * (len(PASS_FAIL) + 4)} sub-metric values differ; max |difference| over all keys {worst:.1e}"
    )


def check_float32(args) -> None:
    from coworld_rl.rewards import ScoringContext, score

    scenes = load(args, None)
    flips = dict.fromkeys(PASS_FAIL, 0)
    ep = 0.0
    n = 0
    for start in range(0, len(scenes), 64):
        chunk = scenes[start : start + 64]
        ctx = ScoringContext.from_scenes(chunk, device=args.device)
        traj = torch.as_tensor(candidates(chunk, args.check_float32, seed=start))
        a = score(ctx, traj)
        b = score(ctx, traj, sim_dtype=torch.float32)
        for k in PASS_FAIL:
            flips[k] += int((a[k] != b[k]).sum())
        ep = max(ep, float((a["ep"] - b["ep"]).abs().max()))
        n += a["pdms"].numel()
    print(
        f"float32 simulation vs float64 on {len(scenes)} scenes x {args.check_float32} candidates ({n}): "
        f"flipped {flips} (total {sum(flips.values())}); max |EP diff| {ep:.2e}"
    )


def bench_table(args, scenes, ctx, threads: int) -> None:
    """One table: every G, reference vs fast (and the loop), at ``threads`` torch threads."""
    from coworld_rl.rewards import score
    from coworld_rl.rewards.loop_reference import score_loop

    torch.set_num_threads(threads)
    rows, per_batch, flips, values = [], {}, 0, 0
    for g in args.groups:
        traj = torch.as_tensor(candidates(scenes, g, seed=g))
        n = len(scenes) * g
        wr, cr, _, rr = timed(lambda: score(ctx, traj, reference=True), args.repeats, args.device)
        wf, cf, mf, rf = timed(lambda: score(ctx, traj, fast=True), args.repeats, args.device)
        gl = min(g, args.loop_cap)
        loop_rate, loop_diff = float("nan"), float("nan")
        if gl:
            t0 = time.perf_counter()
            loop = score_loop(scenes, traj[:, :gl].numpy())
            loop_rate = len(scenes) * gl / (time.perf_counter() - t0)
            loop_diff = float(np.abs(rf["pdms"][:, :gl].cpu().numpy() - loop["pdms"]).max())
        diff = differences(rr, rf)
        flips += diff
        values += n * (len(PASS_FAIL) + 4)
        per_batch[g] = wf
        rows.append(
            (
                g,
                n,
                loop_rate,
                n / wr,
                n / cr,
                n / wf,
                n / mf,
                n / cf,
                "identical" if diff == 0 else f"{diff} differ",
                loop_diff,
                float(rf["pdms"].mean()),
            )
        )
    print(
        f"\ntorch threads {threads}; loadavg {open('/proc/loadavg').read().split()[:3]} (2 cores; other jobs share "
        f"them)\n"
    )
    print(
        "| G | candidates | loop cand/s | reference cand/s | reference cand/CPU-s | fast cand/s | fast cand/s (median) "
        "| fast cand/CPU-s | fast / reference (wall) | fast / reference (CPU) | fast vs reference sub-metrics "
        "| max abs(PDMS - loop) | mean PDMS |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|---:|")
    for g, n, loop, rw, rc, fw, fm, fc, same, ld, mean in rows:
        print(
            f"| {g} | {n} | {loop:,.2f} | {rw:,.0f} | {rc:,.0f} | {fw:,.0f} | {fm:,.0f} | {fc:,.0f} | {fw / rw:.2f}x "
            f"| {fc / rc:.2f}x | "
            f"{same} | {ld:.1e} | {mean:.3f} |"
        )
    print(
        f"\nflips: {flips} of {values} sub-metric values differ between the fast and the reference path "
        f"({len(PASS_FAIL)} pass/fail + EP, EP v2, PDMS, EPDMS per candidate)"
    )
    if 4 in per_batch and 64 in per_batch:
        print(
            f"cost of G=64 relative to G=4 (fast path, wall time per call): {per_batch[64] / per_batch[4]:.1f}x "
            "for 16x the candidates"
        )


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", default=None, help="data directory (test split); synthetic scenes when omitted")
    p.add_argument("--scenes", type=int, default=8, help="scenes (B)")
    p.add_argument("--groups", type=int, nargs="+", default=[4, 64, 256, 4096], help="candidates per scene (G)")
    p.add_argument("--threads", type=int, nargs="+", default=[2], help="torch threads (one table each)")
    p.add_argument("--device", default="cpu", help="scorer device (cpu, cuda)")
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="processes per fast call (FAST['workers']: the caller + workers - 1 spawned; default: FAST's)",
    )
    p.add_argument("--loop-cap", type=int, default=1, help="candidates per scene the loop scores at each G (0: skip)")
    p.add_argument(
        "--repeats", type=int, default=2, help="timed repeats of each batched path (best and median reported)"
    )
    p.add_argument(
        "--check-float32",
        type=int,
        default=0,
        metavar="G",
        help="instead: count sub-metrics flipped by a float32 simulation on the whole test split",
    )
    p.add_argument(
        "--check-reference",
        type=int,
        default=0,
        metavar="G",
        help="instead: count sub-metrics that differ between the fast and the reference path on the whole test split",
    )
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads[0])
    if args.workers is not None:
        from coworld_rl.rewards import scorer as scorer_module

        scorer_module.FAST["workers"] = args.workers
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("bench/scorer.py: --device cuda but torch sees no CUDA device")
    if args.check_float32:
        check_float32(args)
        return 0
    if args.check_reference:
        check_reference(args)
        return 0
    from coworld_rl.rewards import ScoringContext, score

    scenes = load(args, args.scenes)
    t0 = time.perf_counter()
    ctx = ScoringContext.from_scenes(scenes, device=args.device)
    print(
        f"ScoringContext.from_scenes: {(time.perf_counter() - t0) * 1000:.0f} ms for {len(scenes)} scenes; "
        f"device {args.device}; loadavg {open('/proc/loadavg').read().split()[:3]}"
    )
    warm = torch.as_tensor(candidates(scenes, 2))
    score(ctx, warm, reference=True)  # filter matrices, human metrics, agent tables
    t0 = time.perf_counter()
    score(ctx, warm, fast=True)  # + the fast path's per-context tables (lane sub-cells)
    print(f"fast path's per-context tables (first fast call): {(time.perf_counter() - t0) * 1000:.0f} ms")
    from coworld_rl.rewards.scorer import FAST

    if FAST["workers"] > 1:  # start the worker processes and send them the context (and let them build its tables)
        t0 = time.perf_counter()
        score(
            ctx,
            torch.as_tensor(candidates(scenes, max(FAST["workers"], -(-FAST["min_parallel"] // len(scenes))))),
            fast=True,
        )
        print(
            f"fast path with {FAST['workers']} processes, first call (worker start, context transfer, their tables): "
            f"{(time.perf_counter() - t0) * 1000:.0f} ms"
        )
    for threads in args.threads:
        bench_table(args, scenes, ctx, threads)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
