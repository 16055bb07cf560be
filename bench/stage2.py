"""Stage 2 benchmark: training step time / peak memory per Table 4 configuration (speed only).

::

    python bench/stage2.py step [--batch-size 16] [--steps 10] [--threads 1] [--device cpu] [--out FILE.json]

The Table 4 ablation itself (training + scoring every configuration, with seeds and intervals)
is ``coworld-rl ablate experts`` (:mod:`coworld_rl.workflows.ablate`).

``step``: for each Table 4 configuration it builds the tiny preset's VLM, untrained tiny teachers (targets
cached up front, as the real run does) and, for the dyn branch, an untrained tiny Stage 1 world
model (frozen Wan VAE + trainable DiT), then times full AdamW steps (forward, backward, clip,
step) on synthetic 64 px scenes. Memory: the process's peak RSS so far (CPU; cumulative over the
configurations, run one ``--configs`` at a time for a per-configuration figure) or
``torch.cuda.max_memory_allocated`` (GPU).
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import sys
import time
from pathlib import Path

import torch


def bench_config(name: str, args) -> dict:
    from coworld_rl.data import collate
    from coworld_rl.models.teachers import Teachers, TeachersConfig
    from coworld_rl.models.vlm import Stage2Model, TargetCache, batch_prompts, build_vlm
    from coworld_rl.pretrain.stage2 import TABLE4, tiny
    from coworld_rl.testing import synthetic_scenes

    cfg = tiny()
    cfg.vlm.use_sem, cfg.vlm.use_geo, cfg.vlm.use_dyn = TABLE4[name]
    scenes = synthetic_scenes(args.batch_size, image_size=64)
    batch = collate(scenes)
    vlm = build_vlm(cfg.vlm, batch_prompts(batch))
    vlm.set_traj_stats(batch.future)
    teachers = Teachers(TeachersConfig()).to(args.device).eval().requires_grad_(False)
    cache = None
    if cfg.vlm.use_sem or cfg.vlm.use_geo:
        cache = TargetCache(teachers, cfg.vlm.n_tokens("sem"), cfg.vlm.n_tokens("geo"), {}).fill(scenes)
    wm = None
    if cfg.vlm.use_dyn:
        from coworld_rl.models.wm import WorldModel, WorldModelConfig

        wm = WorldModel(WorldModelConfig()).train()
        wm.requires_grad_(False)
        wm.dit.requires_grad_(True)
    vlm.add_projections(teachers.d_jepa, teachers.d_geo, wm.cond_dim if wm is not None else None)
    model = Stage2Model(vlm, cfg.loss, cache, wm).to(args.device).train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    n_params = sum(p.numel() for p in model.parameters() if p.requires_grad)
    if args.device.startswith("cuda"):
        torch.cuda.reset_peak_memory_stats()

    def step():
        out = model.loss(batch)
        loss = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        if args.device.startswith("cuda"):
            torch.cuda.synchronize()

    for _ in range(2):
        step()  # warm-up
    times = []
    for _ in range(args.steps):
        t = time.perf_counter()
        step()
        times.append(time.perf_counter() - t)
    peak = (
        torch.cuda.max_memory_allocated() / 2**20
        if args.device.startswith("cuda")
        else resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    )
    return {
        "config": name,
        "batch_size": args.batch_size,
        "trainable_params": n_params,
        "step_ms_median": 1000 * statistics.median(times),
        "step_ms_min": 1000 * min(times),
        "peak_mem_mib": peak,
        "mem_kind": "cuda_max_allocated" if args.device.startswith("cuda") else "process_peak_rss",
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    st = sub.add_parser("step", help="training step time and peak memory")
    st.add_argument("--batch-size", type=int, default=16)
    st.add_argument("--steps", type=int, default=10)
    st.add_argument("--threads", type=int, default=1)
    st.add_argument("--device", default="cpu")
    st.add_argument("--configs", default="EgoT,EgoT+Geo+Sem,all", help="comma-separated Table 4 names")
    st.add_argument("--out", default="")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = [bench_config(name, args) for name in args.configs.split(",")]
    print(f"| config | B | trainable params | step ms (median / min) | peak mem MiB ({rows[0]['mem_kind']}) |")
    print("|---|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['config']} | {r['batch_size']} | {r['trainable_params'] / 1e6:.2f}M | "
            f"{r['step_ms_median']:.0f} / {r['step_ms_min']:.0f} | {r['peak_mem_mib']:.0f} |"
        )
    if args.out:
        Path(args.out).write_text(
            json.dumps({"device": args.device, "threads": args.threads, "rows": rows}, indent=2) + "\n"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
