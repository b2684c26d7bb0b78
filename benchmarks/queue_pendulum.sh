#!/usr/bin/env bash
# Issue #24, stability after the peak: InvertedPendulum-v5 and InvertedDoublePendulum-v5 with
# the fix (adv_scale_floor 0.02, the default; tag -fix) and without it (adv_scale_floor 0, -base),
# 5,000-step batches (8 envs) for 300k steps, then the preset's 2,048-step batches for 1M steps.
# Resumable: a cell is skipped once its final.json exists.
#   nice -n 19 bash benchmarks/queue_pendulum.sh > benchmarks/out_queue_pendulum.log 2>&1 &
#   python benchmarks/stability.py      (first iteration at the maximum, the lowest return after it)
set -u
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
B="python benchmarks/trpo_returns.py run --lib optexp"
BIG="steps_per_iter=5000 num_envs=8"
cells=()
for s in 1 2 3 4 5; do cells+=("-fix5k InvertedPendulum-v5 $s 300000 $BIG adv_scale_floor=0.02"); done
for s in 1 2 3 4 5; do cells+=("-base5k InvertedPendulum-v5 $s 300000 $BIG adv_scale_floor=0"); done
for s in 1 2 3 4 5; do cells+=("-fix5k InvertedDoublePendulum-v5 $s 300000 $BIG adv_scale_floor=0.02"); done
for s in 1 2 3 4 5; do cells+=("-base5k InvertedDoublePendulum-v5 $s 300000 $BIG adv_scale_floor=0"); done
for env in InvertedPendulum-v5 InvertedDoublePendulum-v5; do
  for s in 1 2 3 4 5; do cells+=("-fix $env $s 1000000 adv_scale_floor=0.02"); done
  for s in 1 2 3 4 5; do cells+=("-base $env $s 1000000 adv_scale_floor=0"); done
done
# 2026-12-17, after the batch-wise reward scale (d374c83): "-rs5k" as "-fix5k" on the new code;
# "-pr5k" with obs_norm_preserve as well (the normalizer no longer moves the policy,
# docs/tuning.md "The second cause"); InvertedPendulum-v5 on seeds 1-15 (6-15 added to tell
# the two apart), InvertedDoublePendulum-v5 on 1-5. Then the default batch (2,048) for 1M
# steps, every 10th checkpoint kept for benchmarks/cap_drift.py.
P=obs_norm_preserve=true
K="keep_checkpoints=1000 checkpoint_every=10"
for s in 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15; do
  cells+=("-pr5k InvertedPendulum-v5 $s 300000 $BIG $P")
  cells+=("-rs5k InvertedPendulum-v5 $s 300000 $BIG")
done
for s in 1 2 3 4 5; do
  cells+=("-pr5k InvertedDoublePendulum-v5 $s 300000 $BIG $P")
  cells+=("-rs5k InvertedDoublePendulum-v5 $s 300000 $BIG")
done
for s in 1 2 3 4 5; do
  cells+=("-pr InvertedPendulum-v5 $s 1000000 $P $K")
  cells+=("-pr InvertedDoublePendulum-v5 $s 1000000 $P $K")
  cells+=("-rs InvertedPendulum-v5 $s 1000000 $K")
done
# "-prb": -pr with the mean kept inside the action box (bound_mean, added 2026-12-17 after
# InvertedDoublePendulum's policy pushed at −3.4 against the bound ±1 and fell from some resets)
for s in 1 2 3 4 5; do
  cells+=("-prb InvertedDoublePendulum-v5 $s 1000000 $P bound_mean=true $K")
  cells+=("-prb InvertedPendulum-v5 $s 1000000 $P bound_mean=true $K")
done
# "-pf": -pr with obs_norm_absorb=floor (absorb only the share of a move that the information
# floor took from the trust region: all of it at the maximum, none on batches with full
# information; added 2026-12-17 after full absorption saturated Hopper-v5's first layer).
# ONLY="-pf -pf5k" runs just these.
F="$P obs_norm_absorb=floor"
for s in 1 2 3 4 5; do
  cells+=("-pf InvertedPendulum-v5 $s 1000000 $F $K")
  cells+=("-pf InvertedDoublePendulum-v5 $s 1000000 $F $K")
done
for s in 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15; do
  cells+=("-pf5k InvertedPendulum-v5 $s 300000 $BIG $F")
done
# SB3-contrib's TRPO with its defaults (2,048-step rollouts on one env) on the same tasks: the
# issue's "SB3-contrib stays at 1000", on the statistic of the optexp rows (the mean of the
# episodes that end in each batch); python benchmarks/stability.py --tags sb3 pr
for s in 1 2 3 4 5; do
  for env in InvertedPendulum-v5 InvertedDoublePendulum-v5; do cells+=("sb3 $env $s 1000000"); done
done
i=0
for c in "${cells[@]}"; do
  i=$((i + 1))
  if [ -n "${QUEUE_PART:-}" ] && [ $((i % 2)) -ne "$QUEUE_PART" ]; then continue; fi
  # shellcheck disable=SC2086
  set -- $c
  tag=$1; env=$2; seed=$3; steps=$4; shift 4
  # ONLY="-t9 -pf": run just the cells with those tags
  [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $tag "* ]] && continue
  dir="benchmarks/out/$env/optexp$tag-s$seed"
  [ "$tag" = sb3 ] && dir="benchmarks/out/$env/sb3-s$seed"
  [ -f "$dir/final.json" ] && continue
  # a cell another live queue holds (its pid in the lock) is left to it
  [ -f "$dir.lock" ] && kill -0 "$(cat "$dir.lock")" 2>/dev/null && continue
  mkdir -p "benchmarks/out/$env"
  echo $$ > "$dir.lock"
  echo "$(date +%T) start $tag $env seed $seed"
  if [ "$tag" = sb3 ]; then
    python benchmarks/trpo_returns.py run --lib sb3 --env "$env" --seed "$seed" --steps "$steps" \
      > "$dir.log" 2>&1 || echo "failed: $dir"
  else
    $B --env "$env" --seed "$seed" --steps "$steps" --tag="$tag" --set "$@" > "$dir.log" 2>&1 \
      || echo "failed: $dir"
  fi
  rm -f "$dir.lock"
  echo "$(date +%T) done  $tag $env seed $seed"
done
