#!/bin/bash
# As run for docs/experiments/007-dagger-replay.md (round 12), with that machine's paths: /tmp/mj2 holds
# the 0e0d895 main job (data/tiny, runs/tiny), /tmp/dag the earlier DAgger seeds. Replace them to rerun.
cd /work/main && source .venv/bin/activate
for s in 0 1; do
  nice -n 5 coworld-rl rl --mode closed-loop --start /tmp/mj2/runs/tiny/stage3 --out /tmp/dr/bs$s --seed $s --eval-episodes 0 \
     --ppo.dagger-replay 48 --ppo.lr 3e-4 > /tmp/dr/bs$s.log 2>&1 &
done
wait
nice -n 5 coworld-rl eval --closed-loop --episodes 24 --seed-start 5000000 --workers 2 --against stage3 \
  --planner "stage3=/tmp/mj2/runs/tiny/stage3,dagger=$(echo /tmp/dag/s{0..6}/rl-closed | tr ' ' '+'),replay=/tmp/dr/r16s0/rl-closed+/tmp/dr/r16s1/rl-closed,replayB=/tmp/dr/bs0/rl-closed+/tmp/dr/bs1/rl-closed" \
  --out /tmp/dr/evalval > /tmp/dr/evalvalB.log 2>&1
