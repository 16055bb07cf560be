#!/bin/bash
# As run for docs/experiments/007-dagger-replay.md (round 12), with that machine's paths: /tmp/mj2 holds
# the 0e0d895 main job (data/tiny, runs/tiny), /tmp/dag the earlier DAgger seeds. Replace them to rerun.
cd /work/main && source .venv/bin/activate
for s in 2 3 4; do
  nice -n 5 coworld-rl rl --mode closed-loop --start /tmp/mj2/runs/tiny/stage3 --out /tmp/dr/bs$s --seed $s --eval-episodes 0 \
     --ppo.dagger-replay 48 --ppo.lr 3e-4 > /tmp/dr/bs$s.log 2>&1 &
done
wait
nice -n 5 coworld-rl eval --closed-loop --episodes 48 --seed-start 10000300 --workers 2 --against stage3 \
  --planner "stage3=/tmp/mj2/runs/tiny/stage3,replayB=$(echo /tmp/dr/bs{0..4}/rl-closed | tr ' ' '+'),dagger=$(echo /tmp/dag/s{0..6}/rl-closed | tr ' ' '+'),rl=/tmp/mj2/runs/tiny/rl" \
  --out /tmp/dr/test192 > /tmp/dr/test192.log 2>&1
