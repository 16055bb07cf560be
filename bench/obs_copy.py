"""Open-loop ``eval`` speed and rows with planner-owned Observations (issue 31).

    python bench/obs_copy.py OUT.json [--scenes 48] [--repeats 3]
    python bench/obs_copy.py --micro [--scenes 48] [--repeats 20]

Scores synthetic test scenes with the constant-velocity planner and a tiny random-weight HMEF
planner (tests/test_observation.py's) through :func:`coworld_rl.eval.evaluate.score_planner`, and
writes the per-scene PDMS (as float hex, to compare bit for bit) and the best-of-``repeats`` wall
time of each planner and of building the Observations alone. Run it on two commits and compare the
two files (``--compare A.json B.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))


def measure(n: int, repeats: int) -> dict:
    from test_observation import _learned_planners

    from coworld_rl.eval.evaluate import score_planner
    from coworld_rl.rewards import REFERENCE_PLANNERS, metric_cache
    from coworld_rl.testing import synthetic_scenes
    from coworld_rl.types import observe

    torch.manual_seed(0)
    scenes = metric_cache([s.replace(split="test") for s in synthetic_scenes(n, seed=3)])
    planners = {"constant-velocity": REFERENCE_PLANNERS["constant-velocity"](), **_learned_planners(scenes[:4])}
    out: dict = {"scenes": n, "rows": {}, "seconds": {}}
    best = min(_timed(lambda: observe(scenes)) for _ in range(repeats))
    out["seconds"]["observe"] = best
    import inspect

    # the determinism re-plan (issue 31) is a separate cost from the copies: off here, timed apart
    extra = {"check_determinism": False} if "check_determinism" in inspect.signature(score_planner).parameters else {}
    for name, planner in planners.items():
        times, rows = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            rows = score_planner(planner, scenes, batch_size=16, progress=False, **extra)
            times.append(time.perf_counter() - t0)
        out["seconds"][name] = min(times)
        out["rows"][name] = [float(r["pdms"]).hex() for r in rows]
    return out


def micro(n: int, repeats: int) -> None:
    """In one process, interleaved: Observations as read-only views (the code before issue 31, the
    same field checks) against the owned copies, and one eval batch, per scene."""
    import numpy as np

    from coworld_rl.rewards import metric_cache
    from coworld_rl.testing import synthetic_scenes
    from coworld_rl.types import AGENT_RANGE, Observation, _check_fields, observe

    scenes = metric_cache([s.replace(split="test") for s in synthetic_scenes(n, seed=3)])

    def view(a):
        v = a.view()
        v.flags.writeable = False
        return v

    def old_observe(scene):
        o = object.__new__(Observation)
        a0 = scene.agents[0]
        dist = np.hypot(a0[:, 0].astype(np.float64), a0[:, 1].astype(np.float64))
        seen = np.nonzero(scene.agents_valid[0] & (dist < AGENT_RANGE))[0]
        order = seen[np.argsort(dist[seen], kind="stable")]
        for name in Observation.ARRAY_FIELDS:
            a = getattr(scene, name)
            object.__setattr__(o, name, view(a[:1, order] if name.startswith("agents") else a))
        for name in Observation.SCALAR_FIELDS:
            object.__setattr__(o, name, getattr(scene, name))
        _check_fields(o, "old")
        return o

    old, new = [], []
    for _ in range(repeats):
        old.append(_timed(lambda: [old_observe(s) for s in scenes]))
        new.append(_timed(lambda: observe(scenes)))
    print(
        f"observe {n} scenes, best of {repeats}: views {min(old) * 1e3:.2f} ms, copies {min(new) * 1e3:.2f} ms "
        f"(+{(min(new) - min(old)) / n * 1e6:.1f} us per scene)"
    )


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("out", nargs="?")
    ap.add_argument("--scenes", type=int, default=48)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--compare", nargs=2)
    ap.add_argument("--micro", action="store_true", help="the in-process views-against-copies timing")
    a = ap.parse_args()
    torch.set_num_threads(1)
    if a.micro:
        micro(a.scenes, a.repeats)
        return
    if a.compare:
        x, y = (json.loads(Path(p).read_text()) for p in a.compare)
        for name in x["rows"]:
            same = x["rows"][name] == y["rows"][name]
            print(
                f"{name}: rows bit-identical: {same}; {x['seconds'][name]:.3f}s -> {y['seconds'][name]:.3f}s "
                f"(x{y['seconds'][name] / x['seconds'][name]:.3f})"
            )
        print(f"observe: {x['seconds']['observe']:.4f}s -> {y['seconds']['observe']:.4f}s")
        return
    res = measure(a.scenes, a.repeats)
    Path(a.out).write_text(json.dumps(res, indent=1))
    print(json.dumps(res["seconds"]))


if __name__ == "__main__":
    main()
