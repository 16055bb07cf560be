"""Log replay in closed loop with PlanningEnv overrides (the val and test runs of expert_tracker_*.md).

    python docs/experiments/011-expert-tracker-run.py OUT SEED_START EPISODES FAMILIES [FIELD=VALUE ...]

FAMILIES is comma-separated (one process per family group on a loaded machine); FIELD=VALUE are
PlanningConfig fields (``controller=navsim-lqr``, ``controller_distance=4.0``, ``reactive=False``).
Writes OUT/closed_loop.json and OUT/closed_loop.md as ``coworld-rl eval --closed-loop`` does.
"""

from __future__ import annotations

import sys

from coworld_rl.eval.closed_loop import ClosedLoopConfig, run


def value(key: str, text: str):
    if text in ("True", "False"):
        return text == "True"
    return float(text) if key.endswith(("distance", "_s")) else text


if __name__ == "__main__":
    out, start, n, families = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), tuple(sys.argv[4].split(","))
    overrides = {k: value(k, v) for k, v in (kv.split("=", 1) for kv in sys.argv[5:])}
    cfg = ClosedLoopConfig(
        planner="log-replay", episodes=n, families=families, seed_start=start, out=out, progress=False, workers=1
    )
    run(cfg, **overrides)
