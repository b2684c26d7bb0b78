"""The reverse of the ownership check (issue #18): every key a run accepts changes its result
or its output. For each (algorithm, sampler, baseline) and each owned key, one iteration with a
changed value differs from the reference somewhere: the policy, the value function, the sampler
state or the progress row. Output-only keys (the folder, the progress bar, checkpoints, the
budget) are checked by their own tests and listed in OUTPUT_KEYS."""

from __future__ import annotations

import math

import pytest
import torch

from optexp.config import TrainConfig, make_config, owned_keys
from optexp.envs.make import make_env
from optexp.run.build import build_algorithm

# keys whose effect is on the run's output or its length, tested elsewhere (test_trust,
# test_cli, test_budget, test_total_steps_budget, test_bad_input)
OUTPUT_KEYS = {
    "out", "progress", "checkpoint_every", "keep_checkpoints", "torch_threads",
    "target_return", "iters", "total_steps", "max_env_steps", "algo", "sampling", "env",
    "env_kwargs", "vec_env", "seed", "policy_torso", "vf_torso",
    # speed only: how many branch rollouts run side by side (the same rollouts either way)
    "vine_branch_envs",
    # where sampling runs: Ray actors give the local batches (test_ray; the normalizer is
    # updated per batch there, so with normalize_obs the run differs, by design)
    "backend",
}  # fmt: skip
# keys whose effect shows from the second iteration on (a schedule's slope; a normalizer the
# population methods freeze while a population is evaluated)
TWO_ITERS = {"cem_extra_decay_iters", "cem_extra_decay_steps", "normalize_obs", "obs_norm_preserve"}
# keys read only when the line search backtracks: a trust region far too large makes it
CONTEXT = {"backtrack_ratio": {"max_kl": 5.0}, "max_backtracks": {"max_kl": 5.0}}
# a value per key that changes one small iteration (the defaults' neighbours may not)
EFFECTIVE = {
    "max_kl": 0.3,
    "adv_scale_floor": 10.0,
    "backtrack_ratio": 0.3,
    "max_backtracks": 1,
    "obs_clip": 0.1,
    "obs_norm_preserve": True,
    "bound_mean": True,
    "cg_damping": 10.0,
    "cg_iters": 1,
    "fvp_subsample": 1.0,
    "vf_max_kl": 1.0,
    "vf_damping": 1.0,
    "vf_cg_iters": 1,
    "vf_lr": 0.01,
    "vf_batch_size": 8,
    "vf_iters": 2,
    "pg_lr": 0.5,
    "pg_steps": 3,
    "npg_step_size": 10.0,
    "lam": 0.5,
    "gamma": 0.5,
    "log_std_init": -1.0,
    "policy_hidden": (4,),
    "vf_hidden": (4,),
    "elite_frac": 0.6,
    "dfo_init_std": 0.1,
    "cem_extra_var": 5.0,
    "cem_extra_decay_iters": 1,
    "cem_extra_decay_steps": 1,
    "population": 4,
    "steps_per_iter": 120,
    "num_envs": 4,
    "vine_rollout_len": 3,
    "vine_actions_per_state": 2,
    "vine_q_values": 12,
    "vine_trunk_len": 30,
    "vine_branch_envs": 16,
    "vine_crn": False,
    "normalize_obs": False,
    "normalize_rewards": True,
    "normalize_advantages": False,
    "kl": "max",
    "fisher": "empirical",
    "baseline": "time",
    "pg_optimizer": "sgd",
    "vf_fit": "adam",
    "vf_target": "monte_carlo",
    "advantage": "returns",
}
# keys a configuration owns that can do nothing on the continuous cart-pole: each is a
# documented limitation, not a silent no-op on the tasks it is for
NOT_HERE = {
    "vine_enumerate_max": "only discrete action spaces are enumerated",
    "kl_units": "one action dimension here (|A| = 1): per_factor equals sum; "
    "tests/test_kl_units.py checks it on Reacher-v5 (|A| = 2)",
}
COMBOS = [
    {"algo": "trpo", "sampling": "single_path", "baseline": "value_function"},
    {"algo": "trpo", "sampling": "single_path", "baseline": "time"},
    {"algo": "trpo", "sampling": "vine"},
    {"algo": "npg", "sampling": "single_path"},
    {"algo": "vpg", "sampling": "single_path"},
    {"algo": "cem"},
    {"algo": "cma"},
]
SMALL_SP = {"steps_per_iter": 400, "num_envs": 2}
SMALL_VINE = {
    "num_envs": 2,
    "vine_trunk_len": 40,
    "vine_q_values": 8,
    "vine_branch_envs": 8,
}  # fmt: skip (H = 50: branches end at different steps, so the Q-values differ)


def _cases() -> list[tuple[dict, str]]:
    out = []
    for combo in COMBOS:
        for key in sorted(owned_keys(TrainConfig(**combo))):
            if key not in OUTPUT_KEYS and key not in combo:
                out.append((combo, key))
    return out


def _base(combo: dict) -> dict:
    base = dict(combo)
    if combo.get("sampling") == "single_path":
        base.update(SMALL_SP)
    elif combo.get("sampling") == "vine":
        base.update(SMALL_VINE)
    else:
        base.update(num_envs=2, population=3, env_kwargs={"max_steps": 100})
    return base


def _fingerprint(cfg, iters: int = 1) -> list:
    torch.manual_seed(cfg.seed)
    algo = build_algorithm(cfg, make_env(cfg.env, cfg.num_envs, seed=cfg.seed))[0]
    for _ in range(iters):
        row = algo.iteration().row()
    row = {k: v for k, v in row.items() if not k.startswith("time_")}
    state = algo.state_dict()
    out: list = [sorted((k, None if math.isnan(v) else v) for k, v in row.items())]
    for part in ("policy", "vf"):
        if part in state:
            out += [(k, v.tolist()) for k, v in state[part].items()]
    return out


@pytest.mark.parametrize(("combo", "key"), _cases(), ids=lambda x: str(x))
def test_every_owned_key_changes_the_run(combo, key):
    if key in NOT_HERE:
        pytest.skip(NOT_HERE[key])
    base = {**_base(combo), **CONTEXT.get(key, {})}
    value = EFFECTIVE.get(key)
    assert value is not None, f"no effective value for {key}: add one to EFFECTIVE"
    ref = make_config(base)
    changed = make_config({**base, key: value})
    n = 2 if key in TWO_ITERS else 1
    assert _fingerprint(changed, n) != _fingerprint(ref, n), f"{key}={value!r} changed nothing"
