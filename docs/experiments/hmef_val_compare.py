"""Val re-check of the HMEF defaults: each variant vs the defaults, per-scene PDMS on val, paired over seeds.

Usage: python docs/experiments/hmef_val_compare.py OUT   (OUT of hmef_val_recheck.sh)
"""

import csv
import statistics
import sys
from pathlib import Path

import numpy as np

from coworld_rl.eval.bootstrap import episode_key
from coworld_rl.rl.report import paired_difference

R = Path(sys.argv[1])


def rows(p):
    with open(p) as f:
        return list(csv.DictReader(f))


def load(name):
    out = {}
    for d in sorted(R.glob(f"{name}-s*")):
        f = d / "eval_val" / "scenes.csv"
        if f.is_file():
            out[d.name.split("-s")[-1]] = rows(f)
    return out


base = load("default")
print("variant | seeds | val PDMS per seed | mean | paired diff vs default (seed-matched, episode-clustered 95%)")
for name in ["default", "dropout0", "noperstep", "scale1"]:
    v = load(name)
    seeds = sorted(set(v) & set(base))
    per = [100 * statistics.fmean(float(r["pdms"]) for r in v[s]) for s in sorted(v)]
    mean = statistics.fmean(per) if per else float("nan")
    line = f"{name} | {len(v)} | {', '.join(f'{x:.1f}' for x in per)} | {mean:.1f}"
    if name != "default" and seeds:
        ids = [r["scene_id"] for r in base[seeds[0]]]
        for s in seeds:
            assert [r["scene_id"] for r in v[s]] == ids
        b = np.mean([[float(r["pdms"]) for r in base[s]] for s in seeds], 0)
        a = np.mean([[float(r["pdms"]) for r in v[s]] for s in seeds], 0)
        d = paired_difference(b, a, [episode_key(r) for r in base[seeds[0]]])
        line += f" | {100 * d['mean']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}] over seeds {seeds}"
    print(line)
