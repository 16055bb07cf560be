"""Closed loop at scale: env steps/s with an HMEF planner in the loop, serial driver vs batched.

    .venv/bin/python bench/closed_loop.py [--planner RUN/stage3] [--n 1 8 32 64] [--steps 10] [--workers 2]

Without ``--planner`` it builds a random-weight tiny HMEF (the tiny Stage 2 VLM and teachers, as
``bench/hmef.py latency`` does): the same network shapes and cost as a trained tiny Stage 3.

Rows (all in one run, side by side, on val seeds, families and variants in turn):

* ``serial`` — :func:`coworld_rl.eval.closed_loop.planner_driver`, the one-episode driver: one
  episode at a time, one ``plan`` call of batch 1 per env step (what ``eval --closed-loop
  --batch 1`` and the unbatched RL collector do);
* ``batched N`` — N episodes in lockstep (:mod:`coworld_rl.eval.episodes`): one planner call per
  env step for all N (HMEF's ODE chain in one forward pass, row-exact), then N env steps;
* ``batched N, W processes`` (``--workers``, largest N only) — the same split over W processes with
  a planner each (``eval --closed-loop --workers W``; the RL collector's workers): all their steps
  over the slowest one's wall time;

each without labels and with the exact DAgger label at every step (``expert_labels``; an IDM/MOBIL
simulation of a road copy per state). The ``every 10 (derived)`` rows are the exact-label rows with
nine tenths of their label time taken off (``label_every=10`` labels one state in ten, the same
simulation; the short runs here would never reach a tenth step).
Every configuration drives max(N, 8) episodes for up to ``--steps`` steps each, N at a time (a
slot whose episode ended or ran its steps takes the next episode; resets are timed apart), so the
serial driver and N = 1 drive the same episodes and steps.

Columns: env steps/s (wall), CPU seconds per env step (``process_time``: one process), and the CPU
split per env step: ``planner`` (observation conversion, frozen VLM + teachers, HMEF), ``labels``
(``PlanningEnv.expert_plan``), ``render`` (the top-down frame, ``SceneCutter.frame``), ``tracker``
(LQR + bicycle, ``tracking.track``), ``env`` (the rest of ``PlanningEnv.step``: highway-env's five
ticks, agents, lanes, reward parts) and ``reset``. The serial and batched rows drive the same
episodes, and the bench checks that their rewards and plans are equal where both drove a step
(``rows equal``). The last line is ``batched/serial: X.Xx``, the best batched N over serial, with
HMEF and exact labels on.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import numpy as np

CPU: dict[str, float] = {}


def _timed(name: str, fn):
    def wrapper(*args, **kwargs):
        t = time.process_time()
        try:
            return fn(*args, **kwargs)
        finally:
            CPU[name] = CPU.get(name, 0.0) + time.process_time() - t

    return wrapper


def instrument() -> None:
    """Wrap the env's parts with CPU timers (the same calls, only timed)."""
    from coworld_rl.envs import planning
    from coworld_rl.envs.cutting import SceneCutter

    planning.track = _timed("tracker", planning.track)
    SceneCutter.frame = _timed("render", SceneCutter.frame)
    planning.PlanningEnv.expert_plan = _timed("labels", planning.PlanningEnv.expert_plan)


def build_planner(path: str):
    if path:
        from coworld_rl.models.registry import planner_from_checkpoint

        planner = planner_from_checkpoint(Path(path), "cpu")
        return planner.eval() if hasattr(planner, "eval") else planner
    sys.path.insert(0, str(Path(__file__).parent))
    from hmef import build_planner as tiny

    return tiny(argparse.Namespace(planner=""))


def tasks(n: int, seed0: int) -> list[tuple[str, str, int]]:
    from coworld_rl.envs.scenarios import VARIANTS
    from coworld_rl.types import SCENARIO_FAMILIES

    out = []
    for i in range(n):
        f = SCENARIO_FAMILIES[i % len(SCENARIO_FAMILIES)]
        out.append((f, VARIANTS[f][(i // len(SCENARIO_FAMILIES)) % len(VARIANTS[f])], seed0 + i))
    return out


class Slot:
    def __init__(self, index: int, task: tuple, env_kw: dict):
        from coworld_rl.envs.planning import PlanningEnv

        family, variant, seed = task
        self.index, self.step = index, 0
        self.env = PlanningEnv(family=family, variant=variant, **env_kw)
        self.obs, _ = self.env.reset(seed=seed)


def drive(planner, n: int, steps: int, todo: list, env_kw: dict, trace: dict) -> dict:
    """``max(n, 8)`` episodes of up to ``steps`` steps each, ``n`` in lockstep (0: the serial driver, one
    episode at a time, 8 episodes); ``trace[(episode, step)] = (reward, plan)``."""
    import torch

    from coworld_rl.eval.closed_loop import planner_driver
    from coworld_rl.eval.episodes import batch_driver
    from coworld_rl.models.hmef.features import clear_feature_memo

    clear_feature_memo()  # the planner's in-process feature memo would serve the episodes driven before
    serial = n == 0
    one = planner_driver(planner)
    many = batch_driver(one)
    CPU.clear()
    cpu0, wall0, done = time.process_time(), time.perf_counter(), 0
    nxt = 0

    paused = [0.0, 0.0]  # wall, CPU of resets: outside the step timers (reported per episode)

    def start() -> Slot:
        nonlocal nxt
        before, t, w = dict(CPU), time.process_time(), time.perf_counter()
        slot = Slot(nxt, todo[nxt], env_kw)
        for k in ("labels", "render", "tracker"):  # a reset renders and labels its first state too
            CPU[k] = before.get(k, 0.0)
        paused[0] += time.perf_counter() - w
        paused[1] += time.process_time() - t
        nxt += 1
        return slot

    if serial:
        for _ in range(8):
            slot = start()
            for _ in range(steps):
                t = time.process_time()
                plan = one(slot.env, slot.obs)
                CPU["planner"] = CPU.get("planner", 0.0) + time.process_time() - t
                done += _step(slot, plan, trace)
                if slot.step < 0:
                    break
    else:  # max(n, 8) episodes of up to `steps` steps, n at a time (n < 8: the serial driver's episodes)
        target = max(n, 8)
        live = [start() for _ in range(n)]
        while live:
            t = time.process_time()
            with torch.no_grad():
                plans = many([s.env for s in live], [s.obs for s in live])
            CPU["planner"] = CPU.get("planner", 0.0) + time.process_time() - t
            still = []
            for slot, plan in zip(live, plans):
                done += _step(slot, plan, trace)
                if 0 <= slot.step < steps:
                    still.append(slot)
                elif nxt < target:
                    still.append(start())
            live = still
    wall, cpu = time.perf_counter() - wall0 - paused[0], time.process_time() - cpu0 - paused[1]
    parts = {k: CPU.get(k, 0.0) / done for k in ("planner", "labels", "render", "tracker")}
    parts["env"] = CPU.get("step", 0.0) / done - parts["labels"] - parts["render"] - parts["tracker"]
    return {
        "steps": done,
        "episodes": nxt,
        "steps_per_s": done / wall,
        "cpu_per_step": cpu / done,
        "parts": parts,
        "reset_cpu_per_episode": paused[1] / nxt,
    }


def _step(slot: Slot, plan, trace: dict) -> int:
    t = time.process_time()
    slot.obs, r, term, trunc, _ = slot.env.step(plan)
    CPU["step"] = CPU.get("step", 0.0) + time.process_time() - t
    trace[(slot.index, slot.step)] = (r, np.asarray(plan).tobytes())
    slot.step = -1 if (term or trunc) else slot.step + 1
    return 1


_BARRIER = None


def _init(barrier) -> None:
    global _BARRIER
    _BARRIER = barrier


def _worker(args: tuple) -> dict:
    """One of ``--workers`` processes: its own planner, ``n`` of the episodes, started together."""
    import torch

    path, threads, n, steps, todo, kw = args
    torch.set_num_threads(threads)
    planner = build_planner(path)
    instrument()
    with contextlib.redirect_stderr(sys.stdout):
        drive(planner, 1, 1, todo, {"horizon_s": kw["horizon_s"]}, {})
    _BARRIER.wait()
    return drive(planner, n, steps, todo, kw, {})


def in_workers(a, n: int, todo: list, kw: dict) -> dict:
    """``batched n`` split over ``a.workers`` processes (``n / workers`` episodes in lockstep in each,
    as ``eval --closed-loop --workers W --batch B`` and the RL collector's workers run them): steps/s
    is all their steps over the slowest one's time, CPU s/step the sum of their CPU over all steps."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    w = a.workers
    jobs = [(a.planner, a.threads, n // w, a.steps, todo[k::w], kw) for k in range(w)]
    with ProcessPoolExecutor(w, mp_context=ctx, initializer=_init, initargs=(ctx.Barrier(w),)) as pool:
        res = list(pool.map(_worker, jobs))
    steps = sum(r["steps"] for r in res)
    wall = max(r["steps"] / r["steps_per_s"] for r in res)
    parts = {k: sum(r["parts"][k] * r["steps"] for r in res) / steps for k in res[0]["parts"]}
    return {
        "steps": steps,
        "episodes": sum(r["episodes"] for r in res),
        "steps_per_s": steps / wall,
        "cpu_per_step": sum(r["cpu_per_step"] * r["steps"] for r in res) / steps,
        "parts": parts,
        "reset_cpu_per_episode": sum(r["reset_cpu_per_episode"] * r["episodes"] for r in res)
        / sum(r["episodes"] for r in res),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--planner", default="", help="a Stage 3 / RL run or checkpoint (default: a random tiny HMEF)")
    ap.add_argument("--n", type=int, nargs="+", default=[1, 8, 32, 64], help="batched episode counts")
    ap.add_argument(
        "--steps",
        type=int,
        default=4,
        help="lockstep steps per configuration (serial: per episode)",
    )
    ap.add_argument("--threads", type=int, default=1, help="torch threads")
    ap.add_argument("--seed0", type=int, default=5_000_000, help="first val seed")
    ap.add_argument("--horizon-s", type=float, default=20.0)
    ap.add_argument(
        "--workers", type=int, default=2, help="also run the largest N split over this many processes (0: no)"
    )
    ap.add_argument("--out", default="", help="also write the results as JSON here")
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    load = open("/proc/loadavg").read().split()[:3]
    planner = build_planner(a.planner)
    instrument()
    todo = tasks(8 + max(a.n) * 4, a.seed0)
    labels = {"off": {}, "exact": {"expert_labels": True}}
    with contextlib.redirect_stderr(sys.stdout):
        drive(planner, 1, 1, todo, {"horizon_s": a.horizon_s}, {})  # warm-up: imports, caches
    rows, equal = [], True
    for lname, lkw in labels.items():
        kw = {"horizon_s": a.horizon_s, **lkw}
        ref: dict = {}
        res = drive(planner, 0, a.steps, todo, kw, ref)
        rows.append(("serial", lname, res))
        for n in a.n:
            trace: dict = {}
            rows.append((f"batched {n}", lname, drive(planner, n, a.steps, todo, kw, trace)))
            common = ref.keys() & trace.keys()
            equal &= bool(common) and all(ref[k] == trace[k] for k in common)
        if a.workers > 1:
            n = max(a.n)
            rows.append((f"batched {n}, {a.workers} processes", lname, in_workers(a, n, todo, kw)))
    for name, _, r in [x for x in rows if x[1] == "exact"]:  # label_every=10: a tenth of the label time
        cut = 0.9 * r["parts"]["labels"]
        cpu = r["cpu_per_step"] - cut
        parts = dict(r["parts"], labels=r["parts"]["labels"] / 10)
        derived = dict(r, cpu_per_step=cpu, steps_per_s=r["steps_per_s"] * r["cpu_per_step"] / cpu, parts=parts)
        rows.append((name, "every 10 (derived)", derived))
    load_end = open("/proc/loadavg").read().split()[:3]
    print(
        f"planner: {a.planner or 'random tiny HMEF'}; torch threads {a.threads}; "
        f"load {' '.join(load)} -> {' '.join(load_end)}"
    )
    head = "| driver | labels | env steps | steps/s | CPU s/step | planner | labels | render | tracker | env | reset |"
    print(head + "\n|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for name, lname, r in rows:
        p = r["parts"]
        cells = " | ".join(f"{1000 * p[k]:.1f}" for k in ("planner", "labels", "render", "tracker", "env"))
        print(
            f"| {name} | {lname} | {r['steps']} | {r['steps_per_s']:.1f} | {r['cpu_per_step']:.4f} | {cells} "
            f"| {1000 * r['reset_cpu_per_episode']:.0f} |"
        )
    print(
        "(CPU split in ms per env step; resets are outside the step timers: reset = CPU ms per episode, "
        "its first label included)"
    )
    print(f"rows equal (batched vs serial rewards and plans, where both drove a step): {equal}")
    if a.out:
        Path(a.out).write_text(json.dumps({"load": [load, load_end], "rows": rows, "rows_equal": equal}, indent=1))

    def ratio(batched: str, serial: str) -> tuple[float, float, str]:
        ref = next(r for name, lname, r in rows if name == "serial" and lname == serial)
        best = max(
            ((r, name) for name, lname, r in rows if name != "serial" and lname == batched),
            key=lambda x: x[0]["steps_per_s"],
        )
        return best[0]["steps_per_s"] / ref["steps_per_s"], ref["cpu_per_step"] / best[0]["cpu_per_step"], best[1]

    ten = "every 10 (derived)"
    for batched, serial in (("off", "off"), (ten, ten), (ten, "exact"), ("exact", "exact")):
        x, c, name = ratio(batched, serial)
        print(f"{name} (labels {batched}) / serial (labels {serial}): {x:.1f}x steps/s, {c:.1f}x less CPU per step")
    x, _, name = ratio("exact", "exact")
    print(f"batched/serial: {x:.1f}x")


if __name__ == "__main__":
    main()
