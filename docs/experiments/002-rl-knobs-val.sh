#!/usr/bin/env bash
# The RL knobs of issue 10 chosen on val: one change from the tiny RL preset per row, 2 RL seeds each,
# from one Stage 3 checkpoint at the preset's full budget. Usage:
#   docs/experiments/002-rl-knobs-val.sh STAGE3 DATA OUT [JOBS]
# STAGE3: a Stage 3 run (runs/tiny/stage3 after the main job); DATA: its scene data; JOBS (default 2)
# sweep processes share the rows (every trial is its own folder; a final pass builds the table, on
# test, and again on val with each row's paired difference from the default: OUT/sweep.md).
set -euo pipefail
STAGE3=$1; DATA=$2; OUT=$3; JOBS=${4:-2}
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
ROWS=("default" "sde.noise_level=0.5" "sde.noise_level=0.15" "grpo.train_steps=3" "grpo.kl_coef=0.01" "lr=3e-4"
      "grpo.bc_coef=0" "grpo.clip_epsilon=0.05")
# the base is the preset as it was then, all ten denoising steps trained (the preset now trains K' = 3)
sweep() { .venv/bin/coworld-rl sweep --rewards pdms --vary "$1" --seeds 2 --from "$STAGE3" --data "$DATA" --out "$OUT" --threads 1 \
            --rl.grpo.train-steps 0; }
# the start row is scored first, once, so the parallel passes do not race on it
sweep "default"
for ((j = 0; j < JOBS; j++)); do
  part=""; for ((i = j; i < ${#ROWS[@]}; i += JOBS)); do part+="${part:+; }${ROWS[i]}"; done
  sweep "$part" > "$OUT.part$j.log" 2>&1 &
done
wait
all=""; for r in "${ROWS[@]}"; do all+="${all:+; }$r"; done
sweep "$all"
