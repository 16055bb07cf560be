"""Open-loop PDMS of the log-replay plans (the logged expert futures) on a split, tracked by each lateral law.

    python docs/experiments/011-controller-open-loop.py DATA SPLIT OUT [navsim-lqr|feedforward|scorer]

``scorer`` is the library's scorer untouched (NAVSIM's LQR, rewards/simulate.py: the benchmark's
open-loop number). ``navsim-lqr`` and ``feedforward`` replace only the scorer's simulation step
(``rewards.scorer.simulate_candidates``) by the env's one-plan tracker (:func:`coworld_rl.rewards.tracking.track`)
with that law, in this process: ``navsim-lqr`` must give the scorer's number (the env's tracker equals the
scorer's to 1e-9), ``feedforward`` is what the env's closed-loop controller would give open loop. The EP
reference progress stays the scenes' cached one (PDM-Closed tracked by NAVSIM's LQR at collection).
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from coworld_rl.eval.evaluate import main
from coworld_rl.rewards import scorer
from coworld_rl.rewards.simulate import STATE_KEYS
from coworld_rl.rewards.tracking import track


def env_simulation(controller: str):
    def simulate_candidates(ctx, traj, dtype=torch.float64, reference=False, keys=None, rows_out=None):
        if rows_out is not None:
            raise RuntimeError("the env tracker patch covers the default (not fast) scoring path only")
        b, g, s = traj.shape[0], traj.shape[1], 41
        out = {k: np.zeros((b, g, s)) for k in STATE_KEYS}
        t = traj.detach().cpu().double().numpy()
        for i in range(b):
            init = {
                "vx": float(ctx.v0[i]),
                "ax": float(ctx.ax0[i]),
                "steering": float(ctx.steering0[i]),
                "yaw_rate": float(ctx.yaw_rate0[i]),
            }
            for j in range(g):
                st = track(t[i, j], init, float(ctx.length[i]), controller=controller)
                for k, v in st.items():
                    out[k][i, j] = v
            out["ay"][i, :, 0] = float(ctx.ay0[i])  # the scorer's row 0 holds the scene's lateral acceleration
        return {k: torch.as_tensor(v, dtype=torch.float64) for k, v in out.items()}

    return simulate_candidates


if __name__ == "__main__":
    data, split, out, law = sys.argv[1:5]
    if law != "scorer":
        scorer.simulate_candidates = env_simulation(law)
    main(["--planner", "log-replay", "--data", data, "--split", split, "--out", out])
