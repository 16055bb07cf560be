#!/bin/bash
# The val comparison of docs/experiments/010-anti-drift-arms.md (NOT run yet). Usage:
#   bash docs/experiments/010-anti-drift-arms-val.sh MAIN [OUT]
# MAIN: a finished main job's folder (MAIN/data/tiny, MAIN/runs/tiny/{stage2,teachers,stage3});
# OUT: where the arms go (default /tmp/antidrift). Run from the repository root with its .venv.
set -euo pipefail
MAIN=${1:?usage: 010-anti-drift-arms-val.sh MAIN [OUT]}
OUT=${2:-/tmp/antidrift}
source .venv/bin/activate
mkdir -p "$OUT"
DATA=$MAIN/data/tiny
PDATA=$OUT/data/tiny-perturb

# 1. the perturbed data set: the main job's collect settings, train split perturbed (p 0.5, PlanTF bounds)
nice -n 5 coworld-rl collect --out "$PDATA" --workers 2 --splits train val --perturb.p 0.5 > "$OUT/collect.log" 2>&1
MDATA=$OUT/data/tiny-perturb-mild
nice -n 5 coworld-rl collect --out "$MDATA" --workers 2 --splits train val --perturb.p 0.5 \
  --perturb.lateral 0.5 --perturb.heading 0.1 > "$OUT/collect-mild.log" 2>&1
python - "$DATA" "$PDATA" "$MDATA" <<'PY'
import json, sys
ms = [json.load(open(f"{d}/manifest.json")) for d in sys.argv[1:4]]
sha = lambda m: {s["file"]: s["sha256"] for s in m["shards"] if s["split"] == "val"}
assert all(sha(m) == sha(ms[0]) for m in ms), "val shards differ between the plain and the perturbed data sets"
print("val shards identical:", len(sha(ms[0])))
PY

# 2. Stage 3 arms x seeds 0, 1 (the frozen Stage 2 / teachers of the main job)
arm() {  # arm NAME DATA [stage3 flags...]
  local name=$1 data=$2; shift 2
  for s in 0 1; do
    nice -n 5 coworld-rl pretrain stage3 --data "$data" --out "$OUT/$name/s$s" --stage2 "$MAIN/runs/tiny/stage2" \
      --teachers "$MAIN/runs/tiny/teachers" --optim.seed $s "$@" > "$OUT/$name-s$s.log" 2>&1
  done
}
arm base "$DATA"
arm perturb "$PDATA"
arm nohist "$DATA" --model.history none --model.state-dropout 0.75
arm histdrop "$DATA" --model.history-dropout 0.5
arm copycat "$DATA" --copycat-weight 1.0
arm all "$PDATA" --model.history none --model.state-dropout 0.75 --copycat-weight 1.0
arm perturb-mild "$MDATA"

# 3. open-loop val PDMS (challenging val scenes of the main job's data), per seed
for name in base perturb nohist histdrop copycat all perturb-mild; do
  for s in 0 1; do
    nice -n 5 coworld-rl eval --planner "$OUT/$name/s$s/stage3" --data "$DATA" --split val \
      --out "$OUT/ol/$name-s$s" > "$OUT/ol-$name-s$s.log" 2>&1
  done
done

# 4. closed-loop val score: 96 val episodes (24 per family from 5,000,000), one row per arm over its seeds
rows=""
for name in base perturb nohist histdrop copycat all perturb-mild; do
  rows="$rows${rows:+,}$name=$OUT/$name/s0/stage3+$OUT/$name/s1/stage3"
done
nice -n 5 coworld-rl eval --closed-loop --episodes 24 --seed-start 5000000 --workers 2 --against base \
  --planner "$rows" --out "$OUT/cl-val" > "$OUT/cl-val.log" 2>&1
echo "done: $OUT/ol/*/summary.json, $OUT/cl-val"
