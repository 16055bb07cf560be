"""Benchmark PlanningEnv: env steps/s beside raw highway-env steps/s of the same scenario and traffic.

    .venv/bin/python bench/env.py [--family highway --variant plain --seeds 4 --steps 16]

*Raw* is the scenario's own simulation loop (:class:`coworld_rl.envs.scenarios.Episode`, what
collection runs): the expert drives, ``record(); advance()`` five times per 0.5 s, no frames, no
observation, on the same fast simulation path as the env (vectorised roads, scalar clip, the
Python-float kernels of :mod:`coworld_rl.envs.kernels`). The table also times raw on highway-env's
own code (``Episode(fast=False)``, the same traffic bit for bit), which is what a plain highway-env
user pays per step. *Env* is ``PlanningEnv.step`` on the same seeds (same road, traffic and scripts):
LQR tracking of the plan, the five ticks, the observation (one new 64x64 frame rendered per step,
lanes, agents, command) and the reward parts. The plan is the constant-velocity plan (computing it
is outside the timer; an episode that crashes ends there). Raw runs as many steps of each seed
as the env made on it, so both loops time the same ticks of the same traffic (a crashed
constant-velocity ego ends an obstacle episode within a few steps, and early ticks cost less than
later ones). The ratio is env time per step over raw time per step (target <= 1.3). CPU time
(``process_time``) is reported
beside wall time since the machine is shared; the load average is printed.

``--compare`` also runs the env without its exact per-episode shortcuts (the renderer's near-road
grid and box windows, ``TopDownRenderer.cache_road``; the ttc circumradius prefilter and numpy
separating-axis test, ``planning.TTC_PREFILTER``), interleaved seed by seed with the other two loops so that the load
of a shared machine falls on all three alike, and checks that both give the same observations
and rewards.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


def _cv(obs) -> np.ndarray:
    v = float(np.hypot(*obs["velocity"]))
    p = np.zeros((8, 3), np.float32)
    p[:, 0] = v * np.arange(1, 9) * 0.5
    return p


def raw(family: str, variant: str, seeds: list[int], steps: int, fast: bool = True) -> tuple[float, float, int]:
    from coworld_rl.envs.scenarios import Episode

    wall = cpu = 0.0
    n = 0
    for seed in seeds:
        ep = Episode(family, variant, seed, fast=fast)
        for _ in range(int(round(ep.built.warmup_s / 0.1))):
            ep.record()
            ep.advance()
        ep.record()
        for _ in range(steps):
            if ep.k + 5 >= ep.max_ticks:
                break
            w, c = time.perf_counter(), time.process_time()
            for _ in range(5):
                ep.advance()
                ep.record()
            wall += time.perf_counter() - w
            cpu += time.process_time() - c
            n += 1
    return wall, cpu, n


def env(family: str, variant: str, seeds: list[int], steps: int, trace: list | None = None) -> tuple[float, float, int]:
    from coworld_rl.envs.planning import PlanningEnv

    e = PlanningEnv(family=family, variant=variant)
    wall = cpu = 0.0
    n = 0
    for seed in seeds:
        obs, _ = e.reset(seed=seed)
        for _ in range(steps):
            plan = _cv(obs)
            w, c = time.perf_counter(), time.process_time()
            obs, r, term, trunc, _ = e.step(plan)
            wall += time.perf_counter() - w
            cpu += time.process_time() - c
            n += 1
            if trace is not None:
                trace.append((r, {k: np.array(v) for k, v in obs.items()}))
            if term or trunc:
                break
    return wall, cpu, n


def shortcuts(on: bool) -> None:
    """Switch the env's exact per-episode shortcuts (module doc) on or off."""
    from coworld_rl.envs import planning
    from coworld_rl.envs.render import TopDownRenderer

    TopDownRenderer.cache_road = on
    planning.TTC_PREFILTER = on


def _same(a: list, b: list) -> bool:
    return len(a) == len(b) and all(
        ra == rb and all(np.array_equal(oa[k], ob[k]) for k in oa) for (ra, oa), (rb, ob) in zip(a, b)
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--family", default="highway")
    ap.add_argument("--variant", default="plain")
    ap.add_argument("--seeds", type=int, default=4)
    ap.add_argument("--steps", type=int, default=16, help="env steps per seed (0.5 s each)")
    ap.add_argument("--seed0", type=int, default=10_000_000)
    ap.add_argument("--compare", action="store_true", help="also time the env without its per-episode shortcuts")
    ap.add_argument(
        "--repeat",
        type=int,
        default=1,
        help="run each seed's loops this many times, keep the fastest (a shared machine)",
    )
    a = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    seeds = list(range(a.seed0, a.seed0 + a.seeds))
    load = open("/proc/loadavg").read().split()[:3]
    env(a.family, a.variant, seeds[:1], 2)  # warm imports / caches
    env_loops = ["env"] + (["env_no_shortcuts"] if a.compare else [])
    loops = env_loops + ["raw", "highway_env"]  # the raw loops last: they run the env's step count of the seed
    tot = {k: [0.0, 0.0, 0] for k in loops}
    traces: dict[str, list] = {"env": [], "env_no_shortcuts": []}
    for seed in seeds:  # interleaved: a load change hits every loop alike
        best: dict[str, tuple] = {}
        n_env = a.steps
        for rep in range(a.repeat):
            for name in loops:
                if name in ("raw", "highway_env"):
                    out = raw(a.family, a.variant, [seed], n_env, fast=name == "raw")
                else:
                    shortcuts(name == "env")
                    keep = traces[name] if a.compare and rep == 0 else None
                    out = env(a.family, a.variant, [seed], a.steps, keep)
                    n_env = out[2]
                if name not in best or out[1] < best[name][1]:
                    best[name] = out  # the least loaded of the repeats (the same work each time)
        for name in loops:
            tot[name] = [x + y for x, y in zip(tot[name], best[name])]
    shortcuts(True)
    (rw, rc, rn), (ew, ec, en), (hw, hc, hn) = tot["raw"], tot["env"], tot["highway_env"]
    load_end = open("/proc/loadavg").read().split()[:3]
    res = {
        "scenario": f"{a.family}/{a.variant}",
        "seeds": len(seeds),
        "repeat": a.repeat,
        "loadavg": load,
        "loadavg_end": load_end,
        "raw_steps": rn,
        "raw_steps_per_s_wall": rn / rw,
        "raw_steps_per_s_cpu": rn / rc,
        "env_steps": en,
        "env_steps_per_s_wall": en / ew,
        "env_steps_per_s_cpu": en / ec,
        "ratio_wall": (ew / en) / (rw / rn),
        "ratio_cpu": (ec / en) / (rc / rn),
        "highway_env_steps_per_s_cpu": hn / hc,
        "ratio_cpu_to_highway_env": (ec / en) / (hc / hn),
    }
    rows = [("env", ec / en, ew / en)]
    if a.compare:
        ow, oc, on = tot["env_no_shortcuts"]
        res.update(
            {
                "env_no_shortcuts_steps_per_s_cpu": on / oc,
                "ratio_cpu_no_shortcuts": (oc / on) / (rc / rn),
                "ratio_wall_no_shortcuts": (ow / on) / (rw / rn),
                "identical_observations_and_rewards": _same(traces["env"], traces["env_no_shortcuts"]),
            }
        )
        rows.append(("env, no shortcuts", oc / on, ow / on))
    print(
        f"| scenario | loop | steps/s (cpu) | ratio to raw (cpu) | ratio (wall) | load start / end "
        f"|\n|---|---|---:|---:|---:|---|\n"
        f"| {res['scenario']} | raw | {rn / rc:.1f} | 1 | 1 | {' '.join(load)} / {' '.join(load_end)} |"
    )
    for name, c, w in rows:
        print(f"| {res['scenario']} | {name} | {1 / c:.1f} | {c / (rc / rn):.2f}x | {w / (rw / rn):.2f}x | |")
    print(
        f"| {res['scenario']} | raw, highway-env's own code | {hn / hc:.1f} | {(hc / hn) / (rc / rn):.2f}x | "
        f"{(hw / hn) / (rw / rn):.2f}x | env / it: {res['ratio_cpu_to_highway_env']:.2f}x (cpu) |"
    )
    print(json.dumps(res))


if __name__ == "__main__":
    main()
