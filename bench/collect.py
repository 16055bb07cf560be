"""Benchmark scene collection: scenes/s with 1 and 2 workers, and where the time goes.

    .venv/bin/python bench/collect.py [--episodes 16] [--filter]

Each worker count makes the same shards (seed ranges) of the tiny preset's mix into a scratch
directory; the table reports wall time, raw scenes/s (and per core) and the split of worker time
between simulation, rendering, cutting (array assembly), the scene filter and writing shards.
The baseline beside each row is the 1-worker run (speed-up = ratio of scenes/s).
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import tempfile
import time
from pathlib import Path


def run(workers: int, episodes: int, shards: int, use_filter: bool) -> dict:
    from coworld_rl.envs.collect import collect, tiny

    out = Path(tempfile.mkdtemp(prefix=f"bench-collect-{workers}w-"))
    try:
        cfg = dataclasses.replace(
            tiny(),
            out=out,
            workers=workers,
            episodes_per_shard=episodes,
            filter=use_filter,
            progress=False,
            scenes=10**9,
            test_scenes=0,
            max_shards=shards,
        )
        t0 = time.perf_counter()
        m = collect(cfg)
        wall = time.perf_counter() - t0
        n = m["counts"]["train"]
        return {
            "workers": workers,
            "wall": wall,
            "scenes": n,
            "timing": m["_run"]["timing"],
            "kept": m.get("challenging", {}).get("counts", {}).get("train"),
        }
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--episodes", type=int, default=16, help="episodes per shard")
    ap.add_argument("--shards", type=int, default=4, help="shards per run (split over the workers)")
    ap.add_argument("--filter", action="store_true", help="include the scene filter (coworld_rl.rewards)")
    args = ap.parse_args()
    rows = [run(w, args.episodes, args.shards, args.filter) for w in (1, 2)]
    base = rows[0]["scenes"] / rows[0]["wall"]
    keys = ("simulate", "render", "cut", "filter", "write")
    print(
        f"{'workers':>7} {'scenes':>6} {'wall s':>7} {'scenes/s':>8} {'per core':>8} {'vs 1w':>6}  "
        + " ".join(f"{k:>9}" for k in keys)
        + "   (share of worker time)"
    )
    for r in rows:
        rate = r["scenes"] / r["wall"]
        total = sum(r["timing"].get(k, 0.0) for k in keys) or 1.0
        shares = " ".join(f"{100 * r['timing'].get(k, 0.0) / total:8.1f}%" for k in keys)
        print(
            f"{r['workers']:>7} {r['scenes']:>6} {r['wall']:>7.1f} {rate:>8.1f} {rate / r['workers']:>8.1f} "
            f"{rate / base:>5.2f}x  {shares}"
        )
    if args.filter:
        print("challenging kept: " + ", ".join(f"{r['workers']}w {r['kept']}" for r in rows))


if __name__ == "__main__":
    main()
