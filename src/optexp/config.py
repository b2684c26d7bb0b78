"""Training configuration: one typed dataclass, validated in one place.

CLI flags (``--max-kl``), config-file keys (``max_kl``) and Python keyword arguments
(``optexp.train(max_kl=...)``) are all generated from :class:`TrainConfig`'s fields, so they cannot
disagree. Precedence: field defaults < the environment's preset < config file < explicit flags.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

DEFAULT_ENV = "ContinuousCartPole-v0"


class ConfigError(ValueError):
    """A bad configuration value or key (the CLI prints it as one line, exit status 2)."""


def _doc(text: str, **kw: Any) -> Any:
    return field(metadata={"help": text}, **kw)


@dataclass
class TrainConfig:
    """Everything one training run depends on."""

    env: str = _doc(
        "environment id: ContinuousCartPole-v0 or any Gymnasium id", default=DEFAULT_ENV
    )
    algo: str = _doc("policy optimizer: trpo, npg, vpg, cem or cma", default="trpo")
    sampling: str = _doc(
        "trpo/npg/vpg sampling: single_path (sec. 3.5.1) or vine (sec. 3.5.2)",
        default="single_path",
    )
    iters: int = _doc("policy iterations", default=50)
    steps_per_iter: int = _doc("environment steps per iteration (batch size N)", default=20000)
    num_envs: int = _doc("parallel environments in the vector env", default=20)
    seed: int = _doc("one seed for environments, sampling and initialization", default=0)
    out: str = _doc("run folder (default: runs/<env>-<algo>-s<seed>)", default="")
    gamma: float = _doc("discount γ", default=0.99)
    lam: float = _doc("GAE λ (Eq. 26)", default=0.97)
    max_kl: float = _doc("trust region δ on the mean KL (Eq. 14)", default=0.01)
    cg_iters: int = _doc("conjugate gradient iterations", default=10)
    cg_damping: float = _doc("damping added to the Fisher matrix", default=0.1)
    fvp_subsample: float = _doc("fraction of the batch for Fisher-vector products", default=0.1)
    fisher: str = _doc(
        "Fisher-vector product: analytic (JᵀMJ, Eq. 21), hessian (of the KL) or empirical "
        "(covariance of score gradients, sec. 3.6)",
        default="analytic",
    )
    kl: str = _doc(
        "trust-region divergence: mean (Eq. 14) or max over states (Eq. 13)", default="mean"
    )
    backtrack_ratio: float = _doc("line-search shrink factor", default=0.8)
    max_backtracks: int = _doc("line-search tries", default=10)
    normalize_advantages: bool = _doc(
        "standardize advantages per batch (a deviation from Eq. 35: centering changes the "
        "direction)",
        default=True,
    )
    npg_step_size: float = _doc(
        "npg: the fixed step size 1/λ of θ + (1/λ) A⁻¹g (sec. 3.7)", default=3.0
    )
    pg_optimizer: str = _doc("vpg: adam or sgd (Algorithm 2)", default="adam")
    pg_lr: float = _doc("vpg: policy step size", default=0.1)
    pg_steps: int = _doc("vpg: gradient steps per batch", default=1)
    vine_rollout_len: int = _doc("vine: branch rollout length H (Table 2)", default=50)
    vine_actions_per_state: int = _doc("vine: actions K per rollout-set state (Table 2)", default=4)
    vine_q_values: int = _doc("vine: Q-values per batch = states × K (Table 2)", default=500)
    vine_trunk_len: int = _doc("vine: trunk steps per environment per iteration", default=1000)
    vine_branch_envs: int = _doc("vine: parallel branch environments", default=32)
    vine_enumerate_max: int = _doc(
        "vine: discrete spaces up to this size use every action (exact sum)", default=16
    )
    vine_crn: bool = _doc("vine: common random numbers across a state's branches", default=True)
    population: int = _doc("cem/cma: candidates per iteration, one episode each", default=50)
    elite_frac: float = _doc("cem: elite fraction p (Algorithm 1)", default=0.2)
    dfo_init_std: float = _doc("cem/cma: initial search standard deviation", default=1.0)
    cem_extra_var: float = _doc("cem: initial extra variance Z_0 [SL06]", default=1.0)
    cem_extra_decay_iters: int = _doc(
        "cem: iterations over which the extra variance falls to 0 [SL06]", default=50
    )
    policy_hidden: tuple[int, ...] = _doc("policy hidden sizes; empty = linear", default=())
    log_std_init: float = _doc("initial log std of the Gaussian policy", default=0.0)
    vf_hidden: tuple[int, ...] = _doc("value-function hidden sizes", default=(20,))
    vf_fit: str = _doc("value fitting: trust_region (Eq. 33-34) or adam", default="trust_region")
    vf_max_kl: float = _doc("value trust region ε (Eq. 33)", default=0.1)
    vf_iters: int = _doc("Adam epochs for value fitting (trust_region: one solve)", default=5)
    vf_cg_iters: int = _doc("value trust region: conjugate gradient iterations", default=10)
    vf_damping: float = _doc(
        "value trust region: CG damping relative to the curvature scale 1/σ²", default=1e-3
    )
    vf_lr: float = _doc("Adam step size for value fitting", default=1e-3)
    vf_batch_size: int = _doc("Adam minibatch size for value fitting", default=64)
    normalize_obs: bool = _doc("running observation normalization", default=True)
    normalize_rewards: bool = _doc(
        "scale rewards by the running std of the discounted return", default=False
    )
    obs_clip: float = _doc("clip normalized observations to ±obs_clip", default=10.0)
    checkpoint_every: int = _doc("write a checkpoint every k iterations", default=1)
    torch_threads: int = _doc("torch intra-op threads (0 = torch's default)", default=1)
    target_return: float = _doc("stop once the iteration's mean return reaches this", default=0.0)
    progress: bool = _doc("show the progress bar and per-iteration table", default=True)

    def validate(self) -> TrainConfig:
        """Raise :class:`ConfigError` naming the first bad value and what is allowed."""
        from optexp.algos import REGISTRY as ALGORITHMS
        from optexp.envs.make import check_env_id

        try:
            check_env_id(self.env)
        except ValueError as e:
            raise ConfigError(str(e)) from None
        if self.algo not in ALGORITHMS:
            raise ConfigError(
                f"unknown algorithm {self.algo!r}: use one of {', '.join(ALGORITHMS)}"
            )
        for name, allowed in CHOICES.items():
            if getattr(self, name) not in allowed:
                raise ConfigError(
                    f"{name} must be one of {', '.join(allowed)}, got {getattr(self, name)!r}"
                )
        for name in (
            "iters",
            "steps_per_iter",
            "num_envs",
            "cg_iters",
            "max_backtracks",
            "vf_iters",
            "vf_batch_size",
            "vf_cg_iters",
            "checkpoint_every",
            "pg_steps",
            "vine_rollout_len",
            "vine_actions_per_state",
            "vine_q_values",
            "vine_trunk_len",
            "vine_branch_envs",
            "population",
            "cem_extra_decay_iters",
        ):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ConfigError(f"{name} must be a positive integer, got {v!r}")
        for name in ("gamma", "lam"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {v!r}")
        for name in (
            "max_kl",
            "vf_max_kl",
            "vf_lr",
            "obs_clip",
            "npg_step_size",
            "pg_lr",
            "dfo_init_std",
        ):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise ConfigError(f"{name} must be > 0 and finite, got {v!r}")
        for name in ("cem_extra_var", "vf_damping"):
            v = getattr(self, name)
            if not (v >= 0 and math.isfinite(v)):
                raise ConfigError(f"{name} must be >= 0 and finite, got {v!r}")
        if not 0.0 < self.elite_frac <= 1.0:
            raise ConfigError(f"elite_frac must be in (0, 1], got {self.elite_frac!r}")
        if self.vine_actions_per_state < 2:
            raise ConfigError(
                f"vine_actions_per_state must be >= 2, got {self.vine_actions_per_state!r}"
            )
        if self.cg_damping < 0:
            raise ConfigError(f"cg_damping must be >= 0, got {self.cg_damping!r}")
        if not 0.0 < self.fvp_subsample <= 1.0:
            raise ConfigError(f"fvp_subsample must be in (0, 1], got {self.fvp_subsample!r}")
        if not 0.0 < self.backtrack_ratio < 1.0:
            raise ConfigError(f"backtrack_ratio must be in (0, 1), got {self.backtrack_ratio!r}")
        if any((not isinstance(h, int)) or h < 1 for h in (*self.policy_hidden, *self.vf_hidden)):
            raise ConfigError("hidden sizes must be positive integers")
        if self.torch_threads < 0:
            raise ConfigError(f"torch_threads must be >= 0, got {self.torch_threads!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


FIELD_NAMES = tuple(f.name for f in fields(TrainConfig))
# the fields with a fixed set of values (the CLI shows them as choices)
CHOICES: dict[str, tuple[str, ...]] = {
    "sampling": ("single_path", "vine"),
    "fisher": ("analytic", "hessian", "empirical"),
    "kl": ("mean", "max"),
    "vf_fit": ("trust_region", "adam"),
    "pg_optimizer": ("adam", "sgd"),
}
# keys that older run folders may hold, and the field that replaced them
RENAMED = {"fvp": "fisher"}

# Per-environment presets (applied under the config file and flags).
# Cart-pole: the thesis's linear policy and 20-unit value network (sec. 4.6.2).
# MuJoCo: 64-64 tanh networks with observation normalization, as in every strong published
# TRPO result (ANCHORS.md).
_MUJOCO = {
    "policy_hidden": (64, 64),
    "vf_hidden": (64, 64),
    "steps_per_iter": 2048,
    "num_envs": 8,
    "iters": 488,
    "lam": 0.95,
    "normalize_obs": True,
    "normalize_rewards": True,
    "cg_iters": 15,
    "fvp_subsample": 1.0,
    "vf_fit": "adam",
    "vf_iters": 10,
    "vf_batch_size": 256,
    "vf_lr": 1e-3,
    "pg_lr": 3e-4,
    "npg_step_size": 0.3,
}
PRESETS: dict[str, dict[str, Any]] = {
    "ContinuousCartPole-v0": {},
    "CartPole-v1": {"policy_hidden": (32,), "steps_per_iter": 4000, "num_envs": 8, "iters": 50},
    "Pendulum-v1": {
        "policy_hidden": (64, 64),
        "vf_hidden": (64, 64),
        "steps_per_iter": 4000,
        "num_envs": 8,
        "iters": 100,
        "normalize_obs": True,
        "gamma": 0.95,
    },
    **{
        k: dict(_MUJOCO)
        for k in (
            "Hopper-v5",
            "Walker2d-v5",
            "HalfCheetah-v5",
            "Ant-v5",
            "Humanoid-v5",
            "HumanoidStandup-v5",
            "InvertedPendulum-v5",
            "InvertedDoublePendulum-v5",
            "Reacher-v5",
        )
    },
    # Swimmer: long-horizon credit assignment; λ 0.95 stalls at return ≈ 125, λ 0.99 reaches ≈ 355
    # (BENCHMARKS.md).
    "Swimmer-v5": {**_MUJOCO, "gamma": 0.9999, "lam": 0.99},
}
# Any other Gymnasium id: 64-64 networks (the cart-pole's linear policy is no general default).
GENERIC_PRESET: dict[str, Any] = {
    "pg_lr": 3e-4,
    "policy_hidden": (64, 64),
    "vf_hidden": (64, 64),
    "steps_per_iter": 4000,
    "num_envs": 8,
    "iters": 100,
}


def _coerce(name: str, value: Any) -> Any:
    """Convert a file or keyword value to the field's type, or raise ConfigError."""
    default = getattr(TrainConfig(), name)
    kind = type(default)
    if isinstance(default, tuple):
        if isinstance(value, str):
            value = [v for v in value.replace(",", " ").split() if v]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{name} must be a list of integers, got {value!r}")
        try:
            return tuple(int(v) for v in value)
        except (TypeError, ValueError):
            raise ConfigError(f"{name} must be a list of integers, got {value!r}") from None
    if kind is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false", "1", "0", "yes", "no"):
            return value.lower() in ("true", "1", "yes")
        raise ConfigError(f"{name} must be true or false, got {value!r}")
    if kind is int and isinstance(value, float) and value.is_integer():
        value = int(value)
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    if kind is float and isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if kind is int and isinstance(value, str):
        try:
            return int(value)
        except ValueError:
            raise ConfigError(f"{name} must be an integer, got {value!r}") from None
    if not isinstance(value, kind) or isinstance(value, bool) != (kind is bool):
        raise ConfigError(f"{name} must be of type {kind.__name__}, got {value!r}")
    return value


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a JSON or TOML file of config keys (unknown keys are an error)."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"config file {str(p)!r} does not exist")
    try:
        text = p.read_text()
        data = tomllib.loads(text) if p.suffix == ".toml" else json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"config file {str(p)!r} is not valid: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a table of keys")
    return data


def _renamed(values: dict[str, Any]) -> dict[str, Any]:
    for old, new in RENAMED.items():
        if old in values and new not in values:
            values[new] = values.pop(old)
        values.pop(old, None)
    return values


def make_config(
    overrides: dict[str, Any] | None = None, config_file: str | Path | None = None
) -> TrainConfig:
    """Build and validate a config: defaults < env preset < ``config_file`` < ``overrides``."""
    overrides = _renamed(dict(overrides or {}))
    file_values = _renamed(load_config_file(config_file) if config_file else {})
    for source in (file_values, overrides):
        unknown = [k for k in source if k not in FIELD_NAMES]
        if unknown:
            import difflib

            close = difflib.get_close_matches(unknown[0], FIELD_NAMES, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ConfigError(f"unknown config key {unknown[0]!r}{hint}")
    env = overrides.get("env", file_values.get("env", DEFAULT_ENV))
    from optexp.envs.make import ENV_ALIASES

    canonical = ENV_ALIASES.get(env, env)
    preset = PRESETS.get(canonical, GENERIC_PRESET)
    values: dict[str, Any] = {}
    for source in (preset, file_values, overrides):
        for k, v in source.items():
            values[k] = _coerce(k, v)
    return TrainConfig(**values).validate()
