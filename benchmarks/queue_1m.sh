#!/usr/bin/env bash
# The 1M-step table of BENCHMARKS.md as one resumable queue: each (library, task, seed) cell is
# skipped once its final.json exists; an interrupted optexp cell resumes from its checkpoint.
#   bash benchmarks/queue_1m.sh            (one process; run two copies with QUEUE_PART=0/1 on 2 cores)
set -u
cd "$(dirname "$0")/.."
B="python benchmarks/trpo_returns.py run --steps ${STEPS:-1000000}"
P2="cg_iters=25 vf_iters=20 vf_batch_size=128"   # the MuJoCo preset that optexp ships (config.py)
# tag -p3: after the π_old fix (the line search's KL now includes log σ); -p2 runs predate it
cells=()
for s in 1 2 0 3 4; do cells+=("optexp -p3 Hopper-v5 $s"); done  # the -p2 low seeds first
cells+=("optexp -p3 Ant-v5 0 log_std_init=-1")
for s in 0 1 2 3 4; do cells+=("optexp -p3 Walker2d-v5 $s"); done
for s in 1 2 3 4; do cells+=("optexp -p3 Ant-v5 $s log_std_init=-1"); done
for s in 0 1 2 3 4; do cells+=("optexp -p3 Swimmer-v5 $s"); done
for env in Hopper-v5 Walker2d-v5 Ant-v5 Swimmer-v5; do
  for s in 0 1 2; do cells+=("sb3zoo '' $env $s"); done
done
for env in Walker2d-v5 Ant-v5 Hopper-v5 Swimmer-v5; do
  for s in 0 1 2 3 4; do cells+=("sb3 '' $env $s"); done
done
# ablations (session 2026-12-14): the Hopper spread and the Swimmer regression
SB3LIKE="num_envs=1 normalize_obs=false normalize_rewards=false cg_iters=15 vf_iters=10"
P1="cg_iters=15 vf_iters=10 vf_batch_size=256"   # the preset before 2f175a7
for s in 3 4 0 2; do cells+=("optexp -sb3like Hopper-v5 $s $SB3LIKE"); done
for s in 4 3 0; do cells+=("optexp -e2 Hopper-v5 $s num_envs=2 $P2"); done
cells+=("optexp -e2 Walker2d-v5 2 num_envs=2 $P2")
for s in 0 1 2 3 4; do cells+=("optexp -p1fix Swimmer-v5 $s $P1"); done
# the presets as shipped (-p4: Hopper-v5's own preset), on fresh seeds 5-9
for s in 5 6 7 8 9; do cells+=("optexp -p4 Hopper-v5 $s"); done
for s in 5 6 7 8 9; do cells+=("optexp -p4 Swimmer-v5 $s"); done
for s in 5 6 7 8 9; do cells+=("optexp -p4 Walker2d-v5 $s"); done  # the shared preset, fresh seeds
# Hopper-v5's preset with one normalization switched back on (which one made Hopper bimodal?)
for s in 0 1 2 3 4 5 6 7 8 9; do cells+=("optexp -nr Hopper-v5 $s normalize_rewards=true"); done
for s in 0 1 2 3 4; do cells+=("optexp -no Hopper-v5 $s normalize_obs=true"); done
# Ant-v5 variants on seed 0 (session 2026-12-14 b; the preset gave 2881 on seed 0): unnormalized
# as Hopper's preset, δ 0.02, 1,024 steps a batch, a 256-256 value network, no contact forces in
# the observation (Ant-v4's layout)
cells+=("optexp -a1 Ant-v5 0 $SB3LIKE log_std_init=-1")
cells+=("optexp -a2 Ant-v5 0 $P2 log_std_init=-1 max_kl=0.02")
cells+=("optexp -a3 Ant-v5 0 $P2 log_std_init=-1 steps_per_iter=1024")
cells+=("optexp -a4 Ant-v5 0 $P2 log_std_init=-1 vf_hidden=256,256")
cells+=("optexp -nocf Ant-v5 0 $P2 log_std_init=-1 'env_kwargs={\"include_cfrc_ext_in_observation\": false}'")
# Ant-v5 screens (session 2026-12-17), seeds 1-2 (the preset gave 2583 and 2112 there): the
# thesis's γ 0.995 / λ 0.97, a 256-256 policy, σ₀ = e^-1.5, and twice the batch with twice δ
for s in 1 2; do cells+=("optexp -a5 Ant-v5 $s gamma=0.995 lam=0.97"); done
# -a6 (a 256-256 policy) was stopped at about 310k steps: training return 505 and 356 against
# the preset's 823 and 581 there, at about 4x the time per step
# for s in 1 2; do cells+=("optexp -a6 Ant-v5 $s policy_hidden=256,256"); done
for s in 1 2; do cells+=("optexp -a7 Ant-v5 $s log_std_init=-1.5"); done
for s in 1 2; do cells+=("optexp -a8 Ant-v5 $s steps_per_iter=4096 max_kl=0.02"); done
for s in 1 2 0 3 4; do cells+=("optexp -a9 Ant-v5 $s log_std_init=-2"); done  # σ₀ = e^-2
for s in 1 2; do cells+=("optexp -a10 Ant-v5 $s log_std_init=-2.5"); done  # σ₀ = e^-2.5
# the shared 8-env preset on Hopper-v5 with observation normalization off (reward normalization
# kept): does that alone mend its bimodal outcome (-p3: 3658, 3730, 3659, 2863, 1926)?
for s in 0 1 2 3 4 5 6 7 8 9; do cells+=("optexp -sno Hopper-v5 $s $P2 num_envs=8 normalize_obs=false normalize_rewards=true"); done
# -a9 (σ₀ = e^-2) on fresh seeds 5-9 before the preset changes (seeds 0-4: 2740 ± 82 mean
# action, training 2251 ± 85, against the preset's 2486 ± 148 and 1407 ± 43)
for s in 5 6 7 8 9; do cells+=("optexp -a9 Ant-v5 $s log_std_init=-2"); done
# Hopper-v5's preset as shipped, seed 0, on this session's machine: its time beside -sno's, and
# whether it repeats -sb3like's 3329 on another machine
cells+=("optexp -p5 Hopper-v5 0")
# the shared 8-env preset with both normalizations off (-snn), on the seeds 5-9
# where -sno gave 1976, 2451, 3287, 3425, 3382: is reward normalization the source of its low seeds?
for s in 5 6 7 8 9; do cells+=("optexp -snn Hopper-v5 $s $P2 num_envs=8 normalize_obs=false normalize_rewards=false"); done
# Ant-v5 screens (session 2026-12-17 b), seeds 1-2 against the preset's 2583 and 2112: σ₀ = e⁻²
# with twice δ (a smaller σ caps the mean's step at the same KL), λ 0.98, a longer value fit
# (V explains only ≈ 45% of the return variance before each fit on Ant at σ₀ = e⁻², 99% on
# Hopper), no
# reward normalization, no advantage standardization (then λ 0.9 and 0.85)
for s in 1 2; do cells+=("optexp -a11 Ant-v5 $s log_std_init=-2 max_kl=0.02"); done
for s in 1 2; do cells+=("optexp -a12 Ant-v5 $s lam=0.98"); done
# -a11 gave 2474 and 3382 (mean 2928, the preset 2348): on seeds 0, 3, 4 as well, and σ₀ = e⁻²
# with three times δ
for s in 0 3 4; do cells+=("optexp -a11 Ant-v5 $s log_std_init=-2 max_kl=0.02"); done
for s in 1 2; do cells+=("optexp -a17 Ant-v5 $s log_std_init=-2 max_kl=0.03"); done
# λ 0.98 (-a12) gave 1842 and 2046, below the preset: -a11 with λ 0.9
for s in 1 2; do cells+=("optexp -a18 Ant-v5 $s log_std_init=-2 max_kl=0.02 lam=0.9"); done
for s in 1 2; do cells+=("optexp -a13 Ant-v5 $s vf_iters=50"); done
for s in 1 2; do cells+=("optexp -a14 Ant-v5 $s normalize_rewards=false"); done
# -a18 (λ 0.9 with σ₀ = e⁻², δ 0.02) gave 2808 and 2877: λ 0.9 on the preset itself
for s in 1 2; do cells+=("optexp -a19 Ant-v5 $s lam=0.9"); done
# -a19 gave 3449 on seed 1 (the preset 2583): on seeds 0, 3, 4 as well; λ 0.85
for s in 0 3 4; do cells+=("optexp -a19 Ant-v5 $s lam=0.9"); done
for s in 1 2 0 3 4 5 6 7 8; do cells+=("optexp -a20 Ant-v5 $s lam=0.85"); done  # 0, 3, 4 after 1-2, then 5-8
for s in 1 2 0 3 4 5 6 7 8 9; do cells+=("optexp -a21 Ant-v5 $s lam=0.8"); done  # λ 0.8: seeds 1-2 chose it
# -a21 gave 3874 and 3799 on seeds 1-2: λ 0.75 there, then λ 0.9 without reward normalization
for s in 1 2; do cells+=("optexp -a22 Ant-v5 $s lam=0.75"); done
for s in 1 2; do cells+=("optexp -a23 Ant-v5 $s lam=0.9 normalize_rewards=false"); done
for s in 1 2; do cells+=("optexp -a24 Ant-v5 $s lam=0.8 normalize_rewards=false"); done
# λ 0.8 became the preset (3520 ± 208 over seeds 0-9): five more fresh seeds; λ 0.85's seed 9
for s in 10 11 12 13 14; do cells+=("optexp -a21 Ant-v5 $s lam=0.8"); done
cells+=("optexp -a20 Ant-v5 9 lam=0.85")
# around the new preset, on seeds 1-2: the thesis's γ 0.995 with λ 0.8; δ 0.02 with λ 0.8
for s in 1 2; do cells+=("optexp -a25 Ant-v5 $s lam=0.8 gamma=0.995"); done
for s in 1 2; do cells+=("optexp -a26 Ant-v5 $s lam=0.8 max_kl=0.02"); done
# -a25 and -a26 gave 3010 and 3345 on seeds 1-2, below λ 0.8 (3836): the preset on seeds 15-20
for s in 15 16 17 18 19 20; do cells+=("optexp -a21 Ant-v5 $s lam=0.8"); done
# -a19 on fresh seeds 5-9 (seeds 1-2 chose it)
for s in 5 6 7 8 9; do cells+=("optexp -a19 Ant-v5 $s lam=0.9"); done
# -a15 (no advantage standardization) was run on seed 1 only (2033), and -a16 (σ₀ = e^-1.5 with
# δ 0.02) not at all: their slots went to λ
cells+=("optexp -a15 Ant-v5 1 normalize_advantages=false")
# Ant-v5's preset as shipped (λ 0.95), seed 1, on this session's machine: does it repeat -p3's
# 2583 from the machine of 2026-12-13?
cells+=("optexp -p5 Ant-v5 1")
i=0
for c in "${cells[@]}"; do
  i=$((i + 1))
  if [ -n "${QUEUE_PART:-}" ] && [ $((i % 2)) -ne "$QUEUE_PART" ]; then continue; fi
  eval set -- $c
  lib=$1; tag=$2; env=$3; seed=$4; shift 4
  dir="benchmarks/out/$env/$lib$tag-s$seed"
  [ -f "$dir/final.json" ] && continue
  echo "$(date +%T) start $lib$tag $env seed $seed $*"
  if [ "$lib" = optexp ]; then
    sets=("$@"); [ "$tag" = -p3 ] && sets=($P2 "$@")   # -p3: the shared preset before -p4
    $B --lib optexp --env "$env" --seed "$seed" --tag="$tag" --set "${sets[@]}" > "$dir.log" 2>&1 || echo "failed: $dir"
  else
    mkdir -p "$dir"; $B --lib "$lib" --env "$env" --seed "$seed" > "$dir.log" 2>&1 || echo "failed: $dir"
  fi
  echo "$(date +%T) done  $lib$tag $env seed $seed"
done
