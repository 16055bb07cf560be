#!/bin/bash
# As run for the planned test in docs/experiments/009-dagger-demos.md (round 13), with that machine's
# paths (/tmp/mj2: the 0e0d895 main job; /tmp/d0/s0, s1 from 009-dagger-demos-val.sh). Replace them to rerun.
cd /work/main && source .venv/bin/activate
train() { nice -n 5 coworld-rl rl --mode closed-loop --start /tmp/mj2/runs/tiny/stage3 --out /tmp/d0/s$1 --seed $1 \
            --eval-episodes 0 --ppo.dagger-demos 2009 > /tmp/d0/s$1.log 2>&1; }
train 2 & train 3 & wait
train 4
nice -n 5 coworld-rl eval --closed-loop --episodes 48 --seed-start 10000400 --workers 2 --against stage3 \
  --planner "stage3=/tmp/mj2/runs/tiny/stage3,demos=$(echo /tmp/d0/s{0..4}/rl-closed | tr ' ' '+')" \
  --out /tmp/d0/evaltest > /tmp/d0/evaltest.log 2>&1
for s in 0 1 2 3 4; do
  nice -n 5 coworld-rl eval --planner /tmp/d0/s$s/rl-closed --data /tmp/mj2/data/tiny --split test --out /tmp/d0/oltest/s$s > /tmp/d0/oltest_s$s.log 2>&1
done
