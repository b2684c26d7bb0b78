#!/usr/bin/env bash
# Issue #24: one shared MuJoCo default, chosen on a development set, as one resumable queue.
# Each cell (tag, task, seed, steps, settings) is skipped once its final.json exists; an
# interrupted cell resumes from its checkpoint. Runs go to benchmarks/out/<task>/optexp<tag>-s<seed>.
#   nice -n 19 bash benchmarks/queue_defaults.sh > benchmarks/out_queue_defaults.log 2>&1 &
#   QUEUE_PART=0 / QUEUE_PART=1: every other cell (two copies on two cores)
#   PYTHONPATH=<a snapshot of src>: keep the code fixed while the worktree changes
#   EVIDENCE="t1 d0": also the 1M-step cells of those candidates (seeds 0-4)
#   SB3=1: then SB3-contrib's defaults on Reacher, Pusher and InvertedDoublePendulum (seeds 0-4)
#   ONLY="-t9 -t8": only the cells with those tags; TASKS="Hopper-v5 Ant-v5": only those tasks
#   SCREENS=0: leave out the 300k screen cells (run only the evidence and SB3 cells)
#
# Screens (tags ending in "s") run 300k steps on the tuning seeds 100-101: they only eliminate
# candidates. Evidence is 1M steps on seeds 0-4, which no screen used.
set -u
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1
B="python benchmarks/trpo_returns.py run"
DEV="${TASKS:-Hopper-v5 Walker2d-v5 Swimmer-v5 Ant-v5 Reacher-v5 Pusher-v5 InvertedDoublePendulum-v5}"
# D0: the shared MuJoCo default of config.py (_MUJOCO) on 2026-12-17, spelled out so that the
# Hopper-v5 and Ant-v5 presets do not apply; Swimmer keeps its horizon preset (γ 0.9999, λ 0.99).
D0="policy_hidden=64,64 vf_hidden=64,64 steps_per_iter=2048 num_envs=8 gamma=0.99 lam=0.95
 normalize_obs=true normalize_rewards=true cg_iters=25 fvp_subsample=1.0 vf_fit=adam vf_iters=20
 vf_batch_size=128 vf_lr=1e-3 log_std_init=0.0"
# T1: Tianshou's TRPO batch and σ₀ (16 envs × 64 steps = 1,024 a batch, ~977 updates in 1M;
# log σ₀ −0.5); its orthogonal init with the last policy layer ×0.01 is optexp's already.
T1="$D0 steps_per_iter=1024 num_envs=16 log_std_init=-0.5"
# T2: σ₀ alone (the batch of D0), to tell the two parts of T1 apart.
T2="$D0 log_std_init=-0.5"
# T3: T1 with Tianshou's critic as well: 20 full-batch Adam steps a batch (its batch size 99999),
# not 20 epochs of minibatch 128 (8 steps each): the value fit was 44% of an iteration (#20).
T3="$T1 vf_batch_size=99999"
# T4: D0 with that critic (2,048-step batches of 8 envs): the critic change alone.
T4="$D0 vf_batch_size=99999"
# T5: T2 + T4 (σ₀ e^-0.5 and the full-batch critic), added after the first screens: σ₀ helped
# Ant-v5, the critic Hopper-v5 and Walker2d-v5 (docs/tuning.md).
T5="$D0 log_std_init=-0.5 vf_batch_size=99999"
# T6: T2 with obs_norm_preserve (the observation statistics move once an iteration and the
# input layers absorb the move, models/reparam.py); D0P: D0 with it. Added 2026-12-17 after the
# normalizer was found to move the policy at InvertedPendulum-v5's maximum (docs/tuning.md).
T6="$T2 obs_norm_preserve=true"
D0P="$D0 obs_norm_preserve=true"
# T7: T6 with λ 0.9. At 1M steps T2's Ant-v5 (λ 0.95) gave 1854 on seed 0, against 3452 ± 130
# for Ant's λ 0.8 preset over 21 seeds (docs/tuning.md): λ is the one Ant change that lifted the
# mean policy; 0.9 is the screened compromise (Ant 2963 ± 118 over 10 seeds under the old preset).
T7="$T6 lam=0.9"
# T8: T2 with λ 0.9, without obs_norm_preserve (T6 fell behind T2 on Hopper-v5 at 1M: 1064, 740
# against 3356, 3540; docs/tuning.md)
T8="$T2 lam=0.9"
# T9: T2 with obs_norm_preserve=true obs_norm_absorb=floor: the input layers absorb a move of
# the observation statistics only in the share 1 − √(δ'/δ) that the information floor took from
# the trust region (batches at a task's maximum), so learning batches see the plain running
# normalizer (T6's full absorption saturated 40-46% of Hopper's first-layer units at 1M,
# against 1-3% for T2; docs/tuning.md). T10: the same on T8 (λ 0.9).
T9="$T2 obs_norm_preserve=true obs_norm_absorb=floor"
T10="$T8 obs_norm_preserve=true obs_norm_absorb=floor"
# T11: T10 with Ant's σ₀ (log σ₀ −1): at 1M T8 (σ₀ e^-0.5, λ 0.9) gave Ant-v5 2230 on seed 0,
# where λ 0.9 with σ₀ e⁻¹ (-a19, 10 seeds, the old preset) gave 2963 ± 118 and SB3-contrib's
# defaults 2421 ± 158; the goal needs Ant ahead of SB3 by two standard errors.
T11="$D0 log_std_init=-1.0 lam=0.9 obs_norm_preserve=true obs_norm_absorb=floor"
# T12: T8 with SB3-contrib's trust region in the thesis's units. SB3-contrib's TRPO builds its
# Gaussian as torch's Normal without Independent, so its KL (the line search's test and the
# Hessian that CG inverts) is the *mean over action dimensions*: target_kl 0.01 and damping 0.1
# are δ = 0.01·|A| and damping 0.1·|A| on the summed KL of Eq. (14) (Ant-v5: 0.08 and 0.8).
# With those two alone optexp learns Ant-v5 from σ₀ = 1 as SB3-contrib does (docs/tuning.md).
T12="$T8"
# T13: T12 with T10's observation-statistics move (obs_norm_preserve + obs_norm_absorb=floor):
# T10 held InvertedDoublePendulum-v5 at its maximum from all 100 starts on seed 0 (T8: 13 and 91
# falls), and |A| = 1 there makes T13 = T10 on that task.
T13="$T12 obs_norm_preserve=true obs_norm_absorb=floor"
# T13K: T13 with the issue's 5,000-step batches (8 envs); run as TASKS="InvertedPendulum-v5 ..."
# EVIDENCE="t13k" for the stability goal (the issue's second batch size), 1M steps like the rest.
T13K="$T13 steps_per_iter=5000 num_envs=8"
# T14: T12 with obs_norm_preserve and obs_norm_absorb=floor_live (added 2026-12-18 after T13 fell
# behind T12 on Ant-v5, 2363 / 2724 against 3050 / 4273 on seeds 0-1, where the floor never bound:
# T13 froze the statistics for every batch, floor_live only after batches the floor throttled).
# Where the floor never binds T14 is T12 bit for bit (tests/test_reparam.py): every Ant-v5 T12
# seed and Walker2d-v5 seed 2 (kl_limit = δ·|A| on every iteration). Needs code with floor_live
# (f5bc9da or later); the trust region per action dimension by kl_units, not klscale.
T14="$T8 kl_units=per_factor obs_norm_preserve=true obs_norm_absorb=floor_live"
T14K="$T14 steps_per_iter=5000 num_envs=8"
# T15: T14's settings on code 55afde5 or later, where floor_live absorbs a live batch's drift
# from the statistics it started with (T14's code absorbed none of it; IDP seed 0 fell from 18
# of 100 starts). Where the floor never binds, T15 is T12 bit for bit as T14 was.
T15="$T14"
T15K="$T14K"
klscale() {  # max_kl and cg_damping × the task's action dimension (T12's cells only)
  local d
  case "$1" in
    Hopper-v5) d=3 ;; Walker2d-v5) d=6 ;; Swimmer-v5) d=2 ;; Ant-v5) d=8 ;; Reacher-v5) d=2 ;;
    Pusher-v5) d=7 ;; InvertedDoublePendulum-v5 | InvertedPendulum-v5) d=1 ;;
    HalfCheetah-v5) d=6 ;; Humanoid-v5) d=17 ;;
    *) echo "max_kl=no-action-size-for-$1"; return ;;  # the run refuses the value, loudly
  esac
  echo "max_kl=$(python3 -c "print(0.01 * $d)") cg_damping=$(python3 -c "print(0.1 * $d)")"
}
horizon() {  # the one per-task preset the issue allows: Swimmer's γ (and its λ)
  [ "$1" = Swimmer-v5 ] && echo "gamma=0.9999 lam=0.99"
}
cells=()
for s in 100 101; do
  [ "${SCREENS:-1}" = 0 ] && break
  for env in $DEV; do
    cells+=("-d0s $env $s 300000 $D0 $(horizon $env)")
    cells+=("-t1s $env $s 300000 $T1 $(horizon $env)")
    cells+=("-t3s $env $s 300000 $T3 $(horizon $env)")
  done
done
# T2 before T4: D0 led the first seeds everywhere but Ant-v5, where σ₀ = 1 stalls it
for s in 100 101; do
  [ "${SCREENS:-1}" = 0 ] && break
  for env in $DEV; do cells+=("-t2s $env $s 300000 $T2 $(horizon $env)"); done
done
for s in 100 101; do
  [ "${SCREENS:-1}" = 0 ] && break
  for env in $DEV; do cells+=("-t4s $env $s 300000 $T4 $(horizon $env)"); done
done
for s in 100 101; do
  [ "${SCREENS:-1}" = 0 ] && break
  for env in $DEV; do cells+=("-t5s $env $s 300000 $T5 $(horizon $env)"); done
done
for s in 100 101; do
  [ "${SCREENS:-1}" = 0 ] && break
  for env in $DEV; do
    cells+=("-d0ps $env $s 300000 $D0P $(horizon $env)")
    cells+=("-t6s $env $s 300000 $T6 $(horizon $env)")
    cells+=("-t7s $env $s 300000 $T7 $(horizon $env)")
    cells+=("-t8s $env $s 300000 $T8 $(horizon $env)")
  done
done
for s in 100 101; do
  [ "${SCREENS:-1}" = 0 ] && break
  for env in $DEV; do cells+=("-t12s $env $s 300000 $T12 $(klscale $env) $(horizon $env)"); done
done
# evidence: 1M steps, fresh seeds 0-4, for the candidates in EVIDENCE (the screens' winner; set
# it once they are summarized: EVIDENCE="t1 d0" runs -t1 and -d0 cells), none by default.
for s in 0 1 2 3 4; do
  for env in $DEV; do
    for tag in ${EVIDENCE:-}; do
      var=$(echo "$tag" | tr a-z A-Z)
      extra=""
      case "$tag" in t12 | t13 | t13k) extra=$(klscale "$env") ;; esac
      cells+=("-$tag $env $s 1000000 ${!var} $extra $(horizon $env)")
    done
  done
done
# SB3-contrib TRPO with its defaults on the development tasks that have no such run yet (the
# goal's "ahead of SB3-contrib by two standard errors"): SB3=1 adds them, after the cells above.
if [ -n "${SB3:-}" ]; then
  for s in 0 1 2 3 4; do
    for env in Reacher-v5 Pusher-v5 InvertedDoublePendulum-v5; do cells+=("sb3 $env $s 1000000"); done
  done
fi
i=0
for c in "${cells[@]}"; do
  i=$((i + 1))
  if [ -n "${QUEUE_PART:-}" ] && [ $((i % 2)) -ne "$QUEUE_PART" ]; then continue; fi
  # shellcheck disable=SC2086
  set -- $c
  tag=$1; env=$2; seed=$3; steps=$4; shift 4
  # ONLY="-t9 -pf": run just the cells with those tags
  [ -n "${ONLY:-}" ] && [[ " $ONLY " != *" $tag "* ]] && continue
  if [ "$tag" = sb3 ]; then dir="benchmarks/out/$env/sb3-s$seed"; else
    dir="benchmarks/out/$env/optexp$tag-s$seed"; fi
  [ -f "$dir/final.json" ] && continue
  # a cell another live queue holds (its pid in the lock) is left to it
  [ -f "$dir.lock" ] && kill -0 "$(cat "$dir.lock")" 2>/dev/null && continue
  mkdir -p "benchmarks/out/$env"
  echo $$ > "$dir.lock"
  echo "$(date +%T) start $tag $env seed $seed $steps steps"
  if [ "$tag" = sb3 ]; then
    $B --lib sb3 --env "$env" --seed "$seed" --steps "$steps" > "$dir.log" 2>&1 || echo "failed: $dir"
  else
    $B --lib optexp --env "$env" --seed "$seed" --steps "$steps" --tag="$tag" --set "$@" \
      > "$dir.log" 2>&1 || echo "failed: $dir"
  fi
  rm -f "$dir.lock"
  echo "$(date +%T) done  $tag $env seed $seed"
done
