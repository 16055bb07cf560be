#!/usr/bin/env bash
# Val re-check of the tiny HMEF defaults (issue 9): dropout 0.1, per-step normalisation ranges and
# fusion-logit scale 10, each against a variant, Stage 3 seeds 0 and 1 on one trained Stage 2, scored
# on the val split. Usage: docs/experiments/001-hmef-defaults-val.sh RUN_ROOT DATA OUT
#   RUN_ROOT holds stage2/ and teachers/ (e.g. runs/tiny after the main job), DATA the scene data.
# Then: .venv/bin/python docs/experiments/001-hmef-defaults-compare.py OUT
set -euo pipefail
RUN=$1; DATA=$2; OUT=$3
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
run() { name=$1; seed=$2; shift 2; o=$OUT/$name-s$seed
  [ -f "$o/stage3/summary.json" ] || .venv/bin/coworld-rl pretrain stage3 --data "$DATA" --stage2 "$RUN/stage2" \
    --teachers "$RUN/teachers" --out "$o" --threads 1 --optim.seed "$seed" "$@"
  [ -f "$o/eval_val/summary.json" ] || .venv/bin/coworld-rl eval --planner "$o/stage3" --data "$DATA" --split val --out "$o/eval_val"; }
for seed in 0 1; do
  run default $seed
  run dropout0 $seed --model.dropout 0
  run noperstep $seed --model.no-norm-per-step
  run scale1 $seed --model.fusion-logit-scale 1
done
