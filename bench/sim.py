"""Benchmark the traffic simulation: highway-env's own code, the fast roads, the fast roads + kernels.

    .venv/bin/python bench/sim.py [--seeds 4] [--ticks 200] [--labels 6]

The same episodes (every variant of every family, seeds from ``--seed0``) run under three
settings, interleaved episode by episode so that a load change falls on all three alike:

* ``highway-env``: ``Episode(fast=False)``, highway-env's ``Road`` and functions;
* ``fast roads``: the vectorised road queries and scalar clip of :mod:`coworld_rl.envs.fastroad`;
* ``+ kernels``: also the Python-float lane and vehicle functions of :mod:`coworld_rl.envs.kernels`.

It reports CPU ms per tick (``record(); advance()``, what collection runs) per family and overall,
the ratios, and whether the three logs are identical bit for bit. ``--labels N`` also times N
expert labels (``PlanningEnv.expert_plan``, DAgger's 4 s road-copy rollout) per family with and
without the kernels and compares them.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def episode(fam: str, var: str, seed: int, ticks: int, mode: str) -> tuple[float, list]:
    from coworld_rl.envs.kernels import fast_kernels
    from coworld_rl.envs.scenarios import Episode

    fast_kernels.enabled = mode == "+ kernels"
    try:
        ep = Episode(fam, var, seed, fast=mode != "highway-env")
        n = min(ep.max_ticks - 1, ticks)
        t0 = time.process_time()
        for _ in range(n):
            ep.record()
            ep.advance()
        cpu = time.process_time() - t0
        return cpu / n, [np.asarray(r) for r in ep.rec.rows]
    finally:
        fast_kernels.enabled = True


def labels(fam: str, var: str, seed: int, n: int, kernels: bool) -> tuple[float, list]:
    from coworld_rl.envs.kernels import fast_kernels
    from coworld_rl.envs.planning import PlanningEnv

    fast_kernels.enabled = kernels
    try:
        env = PlanningEnv(family=fam, variant=var)
        env.reset(seed=seed)
        cpu, out = 0.0, []
        for _ in range(n):
            t0 = time.process_time()
            plan = env.expert_plan()
            cpu += time.process_time() - t0
            out.append(plan)
            _, _, term, trunc, _ = env.step(plan)
            if term or trunc:
                break
        return cpu / max(1, len(out)), out
    finally:
        fast_kernels.enabled = True


def _same(a: list, b: list) -> bool:
    return len(a) == len(b) and all(x.shape == y.shape and np.array_equal(x, y) for x, y in zip(a, b))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--seed0", type=int, default=10_000_000)
    ap.add_argument("--ticks", type=int, default=200, help="ticks per episode at most (0.1 s each)")
    ap.add_argument("--labels", type=int, default=6, help="expert labels per family (0: skip)")
    a = ap.parse_args()
    import torch

    from coworld_rl.envs.scenarios import VARIANTS

    torch.set_num_threads(1)
    modes = ("highway-env", "fast roads", "+ kernels")
    load = open("/proc/loadavg").read().split()[:3]
    per: dict[str, dict[str, list]] = {f: {m: [] for m in modes} for f in VARIANTS}
    same = True
    for fam, variants in VARIANTS.items():
        for var in variants:
            for seed in range(a.seed0, a.seed0 + a.seeds):
                logs = {}
                for m in modes:
                    ms, logs[m] = episode(fam, var, seed, a.ticks, m)
                    per[fam][m].append(ms)
                same &= _same(logs[modes[0]], logs[modes[1]]) and _same(logs[modes[0]], logs[modes[2]])
    print(
        f"load {' '.join(load)} -> {' '.join(open('/proc/loadavg').read().split()[:3])}; CPU ms per tick (mean over "
        f"episodes)"
    )
    print(
        "| family | highway-env | fast roads | + kernels | kernels vs fast roads | vs highway-env "
        "|\n|---|---:|---:|---:|---:|---:|"
    )
    rows = list(per.items()) + [("all", {m: [x for f in per.values() for x in f[m]] for m in modes})]
    for fam, d in rows:
        h, f, k = (1e3 * float(np.mean(d[m])) for m in modes)
        print(f"| {fam} | {h:.2f} | {f:.2f} | {k:.2f} | {f / k:.2f}x | {h / k:.2f}x |")
    print(f"logs identical in all three: {same}")
    if a.labels:
        print("| family | label ms | + kernels | ratio | identical |\n|---|---:|---:|---:|---|")
        for fam, variants in VARIANTS.items():
            (slow, x), (fast, y) = (labels(fam, variants[0], a.seed0, a.labels, k) for k in (False, True))
            print(f"| {fam} | {1e3 * slow:.1f} | {1e3 * fast:.1f} | {slow / fast:.2f}x | {_same(x, y)} |")


if __name__ == "__main__":
    main()
