#!/usr/bin/env bash
# usage: docs/experiments/008-stage1-budget.sh NAME SEED STEPS SUBSET  -> Stage 1 (from the f12e189 VAE) -> Stage 2 (its teachers) -> VLM-only on val
set -euo pipefail
name=$1 seed=$2 steps=$3 subset=$4
D=/tmp/tmp.wVWh39gZRO/c/data/tiny; R=/tmp/tmp.wVWh39gZRO/c/runs/tiny
O=/tmp/s1exp/$name; mkdir -p $O; ln -sfn $R/vae $O/vae; ln -sfn $R/teachers $O/teachers
export OMP_NUM_THREADS=1
cd /work/main; P=.venv/bin/coworld-rl
t0=$(date +%s)
$P pretrain stage1 --preset tiny --data $D --out $O --vae $O/vae --threads 1 --eval-scenes 0 \
  --optim.steps $steps --subset $subset --optim.seed $seed > $O/stage1.log 2>&1
t1=$(date +%s)
$P pretrain stage2 --preset tiny --data $D --out $O --teachers $O/teachers --stage1 $O/stage1 --optim.seed $seed > $O/stage2.log 2>&1
t2=$(date +%s)
$P eval --preset tiny --planner $O/stage2 --data $D --split val --out $O/eval-val > $O/eval.log 2>&1
echo "$name stage1 $((t1-t0)) s stage2 $((t2-t1)) s eval $(( $(date +%s)-t2 )) s" > $O/done
