#!/usr/bin/env bash
# The 1M-step comparison of BENCHMARKS.md: optexp and SB3-contrib TRPO, Hopper-v5 and Swimmer-v5,
# seeds 0-2, as two queues that share the machine's two cores. Then the summary table and plot.
set -u
cd "$(dirname "$0")/.."
B="python benchmarks/trpo_returns.py run --steps ${STEPS:-1000000}"
(
  for env in Hopper-v5 Swimmer-v5; do for s in 0 1 2; do $B --lib optexp --env $env --seed $s; done; done
  $B --lib sb3 --env Swimmer-v5 --seed 1; $B --lib sb3 --env Swimmer-v5 --seed 2
) > benchmarks/out_queue_a.log 2>&1 &
(
  for s in 0 1 2; do $B --lib sb3 --env Hopper-v5 --seed $s; done
  $B --lib sb3 --env Swimmer-v5 --seed 0
) > benchmarks/out_queue_b.log 2>&1 &
wait
python benchmarks/trpo_returns.py summary --plot benchmarks/trpo_hopper_swimmer.png
