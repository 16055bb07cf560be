"""HMEF planner benchmarks: planning latency, and the PDMS tables of the Stage 3 issue.

::

    python bench/hmef.py latency --planner runs/NAME/stage3 --data DATA --threads 2
    python bench/hmef.py latency              # untrained tiny Stage 2 + tiny HMEF on synthetic scenes
    python bench/hmef.py pdms --planner runs/NAME/stage3 --data DATA --out runs/NAME/stage3/tables.json

``latency`` reports, per batch size and number of denoising steps, the whole ``plan(batch)``
(frozen VLM and teachers + HMEF) and the HMEF part alone (``encode_condition`` + K denoising
steps on cached features), as milliseconds per scene (minimum over repeats after a warm-up; the 1-minute load average is
recorded, since a shared machine inflates every number).

``pdms`` scores the test split with the NAVSIM-style scorer: the VLM-only planner (Stage 2's
trajectory head, the checkpoint's parent) beside HMEF; HMEF at 5 / 10 / 20 denoising steps; and
HMEF PDMS mean ± std over inference seeds 0..5. The frozen features are computed once and reused.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch


def _timeit(fn, repeats: int) -> float:
    """Minimum wall time over ``repeats`` after a warm-up: on a shared machine the minimum is the
    least disturbed run (the median is logged by the caller's load average note)."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return min(times)


def build_planner(args):
    from coworld_rl.models import hmef as H

    if args.planner:
        return H.load_planner(args.planner, "cpu")
    from coworld_rl.data import collate
    from coworld_rl.models.teachers import Teachers, TeachersConfig
    from coworld_rl.models.vlm import VLMConfig, batch_prompts, build_vlm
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


SUBMETRICS = ("nc", "dac", "ttc", "comfort", "ep", "pdms", "epdms")


def _score_rows(scenes, traj: torch.Tensor) -> dict[str, torch.Tensor]:
    """(B, T, 3) plans -> per-scene sub-metrics (B,) from the NAVSIM-style scorer."""
    from coworld_rl.rewards.scorer import score

    res = score(scenes, traj[:, None].double())
    return {k: res[k][:, 0].float() for k in SUBMETRICS}


def _mean(rows: dict[str, torch.Tensor]) -> dict[str, float]:
    return {k: 100.0 * float(v.mean()) for k, v in rows.items()}


def pdms_tables(args) -> dict:
    """VLM-only vs HMEF, the denoising-step table and the inference-seed table on the test split."""
    from coworld_rl.data import collate, load_scenes
    from coworld_rl.models import hmef as H

    if not args.planner or not args.data:
        raise SystemExit("bench/hmef.py pdms: --planner and --data are required")
    planner = H.load_planner(args.planner, "cpu")
    from coworld_rl.data import read_manifest

    subset = args.subset
    if subset == "auto":  # as `coworld-rl eval`: the challenging test scenes when the filter has run
        subset = (
            "challenging"
            if (read_manifest(args.data).get("challenging") or {}).get("scene_ids", {}).get("test")
            else "all"
        )
    scenes = load_scenes(args.data, "test", subset, limit=args.limit or None)
    if any(s.reference_progress != s.reference_progress for s in scenes):  # NaN: metric cache not run
        from coworld_rl.rewards.cache import metric_cache

        scenes = metric_cache(scenes)
    model = planner.hmef
    feats, vlm_traj = [], []
    for i in range(0, len(scenes), args.eval_batch):
        batch = collate(scenes[i : i + args.eval_batch])
        feats.append(planner.features(batch))
        vlm_traj.append(planner.vlm.plan(batch))
    conds = [model.encode_condition(f) for f in feats]

    def hmef_plans(steps: int, seed: int) -> torch.Tensor:
        out = []
        for i, c in zip(range(0, len(scenes), args.eval_batch), conds):
            ids = [s.scene_id for s in scenes[i : i + args.eval_batch]]
            out.append(model.sample_from_condition(c, H.scene_noise(ids, seed, model.noise_shape()), steps)[0])
        return torch.cat(out)

    with torch.no_grad():
        result = {"n_scenes": len(scenes), "subset": subset, "planner": str(args.planner), "alpha": model.alpha_dict()}
        result["vlm_only"] = _mean(_score_rows(scenes, torch.cat(vlm_traj)))
        result["steps"] = {}
        for k in args.steps:
            result["steps"][str(k)] = _mean(_score_rows(scenes, hmef_plans(k, 0)))
        result["hmef"] = result["steps"].get(str(model.cfg.steps)) or _mean(
            _score_rows(scenes, hmef_plans(model.cfg.steps, 0))
        )
        seeds = [_mean(_score_rows(scenes, hmef_plans(model.cfg.steps, s))) for s in range(args.seeds)]
        result["seeds"] = {
            "per_seed": seeds,
            **{f"{k}_mean": float(torch.tensor([r[k] for r in seeds]).mean()) for k in ("pdms", "epdms")},
            **{f"{k}_std": float(torch.tensor([r[k] for r in seeds]).std()) for k in ("pdms", "epdms")},
        }
        gt = torch.stack([torch.from_numpy(s.future) for s in scenes])
        result["ade"] = {
            "vlm_only": float((torch.cat(vlm_traj)[..., :2] - gt[..., :2]).norm(dim=-1).mean()),
            "hmef": float((hmef_plans(model.cfg.steps, 0)[..., :2] - gt[..., :2]).norm(dim=-1).mean()),
        }
    _print_tables(result)
    return result


def _print_tables(r: dict) -> None:
    head = "".join(f"{k:>8}" for k in SUBMETRICS)
    print(
        f"test scenes: {r['n_scenes']} ({r['subset']})    α: "
        + ", ".join(f"{k} {v:.3f}" for k, v in r["alpha"].items())
    )
    print(f"{'planner':<16}{head}")
    for name, row in (("VLM only", r["vlm_only"]), ("VLM+HMEF", r["hmef"])):
        print(f"{name:<16}" + "".join(f"{row[k]:8.1f}" for k in SUBMETRICS))
    print(f"ADE (m): VLM only {r['ade']['vlm_only']:.3f}, HMEF {r['ade']['hmef']:.3f}")
    print(f"{'steps':<16}{head}")
    for k, row in r["steps"].items():
        print(f"{'K=' + k:<16}" + "".join(f"{row[m]:8.1f}" for m in SUBMETRICS))
    s = r["seeds"]
    print(
        f"seeds 0..{len(s['per_seed']) - 1}: PDMS {s['pdms_mean']:.3f} ± {s['pdms_std']:.3f}, "
        f"EPDMS {s['epdms_mean']:.3f} ± {s['epdms_std']:.3f}"
    )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", nargs="?", choices=("latency", "pdms"), default="latency")
    ap.add_argument(
        "--planner", default="", help="stage3 run or checkpoint folder (latency default: untrained tiny models)"
    )
    ap.add_argument("--data", default="", help="data dir; test scenes are used (latency default: synthetic scenes)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--batch", type=int, nargs="+", default=[1, 64], help="latency: batch sizes")
    ap.add_argument("--steps", type=int, nargs="+", default=None, help="denoising steps (latency: 10; pdms: 5 10 20)")
    ap.add_argument("--repeats", type=int, default=3, help="latency: timed repeats")
    ap.add_argument("--seeds", type=int, default=6, help="pdms: inference seeds 0..N-1")
    ap.add_argument(
        "--subset",
        default="auto",
        choices=("auto", "all", "challenging"),
        help="pdms: test scenes (auto: challenging when the manifest lists them, as coworld-rl eval)",
    )
    ap.add_argument("--limit", type=int, default=0, help="pdms: at most this many test scenes (0 = all)")
    ap.add_argument("--eval-batch", type=int, default=64, help="pdms: scenes per forward pass")
    ap.add_argument("--out", default="", help="write the results as JSON here")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.mode == "pdms":
        args.steps = args.steps or [5, 10, 20]
        result = pdms_tables(args)
        if args.out:
            Path(args.out).parent.mkdir(parents=True, exist_ok=True)
            Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
        return 0
    args.steps = args.steps or [10]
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
                t_head = _timeit(
                    lambda: model.sample_from_condition(model.encode_condition(feats), noise, k), args.repeats
                )
            planner.steps = k
            t_plan = _timeit(lambda: planner.plan(batch), args.repeats)
            row = {
                "batch": b,
                "steps": k,
                "threads": args.threads,
                "plan_ms_per_scene": 1e3 * t_plan / b,
                "hmef_ms_per_scene": 1e3 * t_head / b,
                "features_ms_per_scene": 1e3 * t_feat / b,
                "plan_ms_per_batch": 1e3 * t_plan,
            }
            rows.append(row)
            print(
                f"B={b:3d} K={k:2d} threads={args.threads}: plan {row['plan_ms_per_scene']:8.2f} ms/scene "
                f"(frozen features {row['features_ms_per_scene']:7.2f}, HMEF {row['hmef_ms_per_scene']:7.2f}); "
                f"batch {row['plan_ms_per_batch']:8.1f} ms",
                flush=True,
            )
    import os

    result = {
        "load_average_1min": os.getloadavg()[0],
        "planner": args.planner or "untrained tiny",
        "n_params_hmef": sum(p.numel() for p in model.parameters()),
        "rows": rows,
    }
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(result, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
