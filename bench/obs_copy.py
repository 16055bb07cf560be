"""Open-loop ``eval`` speed and rows with planner-owned Observations (issue 31).

    python bench/obs_copy.py OUT.json [--scenes 48] [--repeats 3]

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
    for name, planner in planners.items():
        times, rows = [], None
        for _ in range(repeats):
            t0 = time.perf_counter()
            rows = score_planner(planner, scenes, batch_size=16, progress=False)
            times.append(time.perf_counter() - t0)
        out["seconds"][name] = min(times)
        out["rows"][name] = [float(r["pdms"]).hex() for r in rows]
    return out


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
    a = ap.parse_args()
    torch.set_num_threads(1)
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
