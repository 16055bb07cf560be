"""Planning latency of the HMEF planner per scene, at B = 1 and B = 64 (CPU threads fixed).

::

    python bench/hmef.py --planner runs/NAME/stage3 --data DATA --threads 2
    python bench/hmef.py                      # untrained tiny Stage 2 + tiny HMEF on synthetic scenes

Reports, per batch size and number of denoising steps: the whole ``plan(batch)`` (frozen VLM and
teachers + HMEF) and the HMEF part alone (``encode_condition`` + K denoising steps on cached
features), as milliseconds per scene (median over repeats, after a warm-up).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch


def _timeit(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def build_planner(args):
    from coworld_rl.models import hmef as H

    if args.planner:
        return H.load_planner(args.planner, "cpu")
    from coworld_rl.data import collate
    from coworld_rl.models.teachers import Teachers, TeachersConfig
    from coworld_rl.models.vlm import VLMConfig, build_vlm
    from coworld_rl.models.vlm_text import batch_prompts
    from coworld_rl.testing import synthetic_scenes

    batch = collate(synthetic_scenes(8))
    vlm, teachers = build_vlm(VLMConfig(), batch_prompts(batch)).eval(), Teachers(TeachersConfig()).eval()
    feats = H.compute_features(vlm, teachers, batch)
    model = H.HMEF(H.tiny(), H.input_dims(feats))
    model.normalizer.fit(batch.future)
    return H.HMEFPlanner(model.eval(), vlm, teachers)


def scenes_for(args, n: int):
    from coworld_rl.testing import synthetic_scenes

    if args.data:
        from coworld_rl.data import load_scenes

        scenes = load_scenes(args.data, "test", "all", limit=n)
        while len(scenes) < n:
            scenes = scenes + scenes
        return scenes[:n]
    return [s.replace(split="test") for s in synthetic_scenes(n, seed=5)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--planner", default="", help="stage3 run or checkpoint folder (default: untrained tiny models)")
    ap.add_argument("--data", default="", help="data dir; test scenes are used (default: synthetic scenes)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64])
    ap.add_argument("--steps", type=int, nargs="+", default=[10])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--out", default="", help="write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    from coworld_rl.data import collate

    planner = build_planner(args)
    model = planner.hmef
    rows = []
    for b in args.batch:
        batch = collate(scenes_for(args, b))
        with torch.no_grad():
            feats = planner.features(batch)
            t_feat = _timeit(lambda: planner.features(batch), args.repeats)
        for k in args.steps:
            noise = torch.randn(b, *model.noise_shape())
            with torch.no_grad():
                t_head = _timeit(lambda: model.sample_from_condition(model.encode_condition(feats), noise, k), args.repeats)
            planner.steps = k
            t_plan = _timeit(lambda: planner.plan(batch), args.repeats)
            row = {"batch": b, "steps": k, "threads": args.threads, "plan_ms_per_scene": 1e3 * t_plan / b,
                   "hmef_ms_per_scene": 1e3 * t_head / b, "features_ms_per_scene": 1e3 * t_feat / b,
                   "plan_ms_per_batch": 1e3 * t_plan}
            rows.append(row)
            print(f"B={b:3d} K={k:2d} threads={args.threads}: plan {row['plan_ms_per_scene']:8.2f} ms/scene "
                  f"(frozen features {row['features_ms_per_scene']:7.2f}, HMEF {row['hmef_ms_per_scene']:7.2f}); "
                  f"batch {row['plan_ms_per_batch']:8.1f} ms", flush=True)
    result = {"planner": args.planner or "untrained tiny", "n_params_hmef": sum(p.numel() for p in model.parameters()),
              "rows": rows}
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
