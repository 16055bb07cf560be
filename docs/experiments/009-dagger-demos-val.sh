#!/bin/bash
# As run for docs/experiments/009-dagger-demos.md (round 13), with that machine's paths: /tmp/mj2 holds
# the 0e0d895 main job (data/tiny, runs/tiny), /tmp/dr/bs0, bs1 round 12's variant B seeds. Replace them to rerun.
cd /work/main && source .venv/bin/activate
for s in 0 1; do
  nice -n 5 coworld-rl rl --mode closed-loop --start /tmp/mj2/runs/tiny/stage3 --out /tmp/d0/s$s --seed $s --eval-episodes 0 \
     --ppo.dagger-demos 2009 > /tmp/d0/s$s.log 2>&1 &
done
wait
nice -n 5 coworld-rl eval --closed-loop --episodes 24 --seed-start 5000000 --workers 2 --against stage3 \
  --planner "stage3=/tmp/mj2/runs/tiny/stage3,replayB=/tmp/dr/bs0/rl-closed+/tmp/dr/bs1/rl-closed,demos=/tmp/d0/s0/rl-closed+/tmp/d0/s1/rl-closed" \
  --out /tmp/d0/evalval > /tmp/d0/evalval.log 2>&1
for p in /tmp/mj2/runs/tiny/stage3 /tmp/dr/bs0/rl-closed /tmp/dr/bs1/rl-closed /tmp/d0/s0/rl-closed /tmp/d0/s1/rl-closed; do
  n=$(echo $p | tr '/' '_')
  nice -n 5 coworld-rl eval --planner $p --data /tmp/mj2/data/tiny --split val --out /tmp/d0/ol/$n > /tmp/d0/ol_$n.log 2>&1
done
