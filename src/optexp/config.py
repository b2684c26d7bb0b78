"""Training configuration: one typed dataclass, validated in one place.

CLI flags (``--max-kl``), config-file keys (``max_kl``) and Python keyword arguments
(``optexp.train(max_kl=...)``) are all generated from :class:`TrainConfig`'s fields, so they cannot
disagree. Precedence: field defaults < the environment's preset < config file < explicit flags.

Validation is table-driven: each field declares a constraint (``check=`` in its metadata: an
:class:`Int`, :class:`Real`, :class:`Choice`, ...) that converts a flag, file or keyword value to
the field's type and rejects NaN, ±inf and out-of-range values with one line naming the value
and what is allowed. :meth:`TrainConfig.validate` runs them all in one loop, so a new field gets
the same checks by declaring its constraint.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from optexp.errors import ConfigError

DEFAULT_ENV = "ContinuousCartPole-v0"
PRESET_DIR = Path(__file__).parent / "experiments" / "presets"
CONFIG_SUFFIXES = (".toml", ".json")


# ---------------------------------------------------------------------------------------------
# Constraints: convert a value to the field's type and check it, or raise ConfigError.


def _fmt_num(x: float) -> str:
    if isinstance(x, int) and abs(x) >= 10_000:
        return f"{x:_}".replace("_", ",")
    return repr(x)


@dataclass(frozen=True, kw_only=True)
class Int:
    """An integer in ``[lo, hi]``; ``"1e6"`` and ``2.0`` are accepted, ``2.5`` and ``True`` not;
    ``optional`` also allows ``None`` (off)."""

    lo: int = 1
    hi: int = 10**9
    optional: bool = False

    def describe(self) -> str:
        return f"an integer in [{_fmt_num(self.lo)}, {_fmt_num(self.hi)}]"

    def metavar(self) -> str:
        return "INT"

    def coerce(self, name: str, v: Any) -> int | None:
        if self.optional and (v is None or (isinstance(v, str) and v.lower() in ("none", "off"))):
            return None
        x: Any = v
        if isinstance(x, str):
            s = x.strip()
            try:
                x = int(s)
            except ValueError:
                try:
                    x = float(s)
                except ValueError:
                    raise ConfigError(f"{name} must be {self.describe()}, got {v!r}") from None
        if isinstance(x, float):
            if not (math.isfinite(x) and x.is_integer() and abs(x) < 2**63):
                raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
            x = int(x)
        if not isinstance(x, int) or isinstance(x, bool):
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        if not self.lo <= x <= self.hi:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        return x


@dataclass(frozen=True, kw_only=True)
class Real:
    """A finite number in an interval; ``optional`` also allows ``None`` (off)."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    optional: bool = False

    def describe(self) -> str:
        if self.lo == -math.inf and self.hi == math.inf:
            return "a finite number"
        if self.hi == math.inf:
            return f"a finite number {'>' if self.lo_open else '>='} {self.lo:g}"
        if self.lo == -math.inf:
            return f"a finite number {'<' if self.hi_open else '<='} {self.hi:g}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"a number in {left}{self.lo:g}, {self.hi:g}{right}"

    def metavar(self) -> str:
        return "FLOAT"

    def coerce(self, name: str, v: Any) -> float | None:
        if self.optional and (v is None or (isinstance(v, str) and v.lower() in ("none", "off"))):
            return None
        x: Any = v
        if isinstance(x, str):
            try:
                x = float(x.strip())
            except ValueError:
                raise ConfigError(f"{name} must be {self.describe()}, got {v!r}") from None
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        x = float(x)
        ok = math.isfinite(x)
        ok = ok and (x > self.lo if self.lo_open else x >= self.lo)
        ok = ok and (x < self.hi if self.hi_open else x <= self.hi)
        if not ok:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        return x


@dataclass(frozen=True, kw_only=True)
class Choice:
    """One of a fixed set of strings (``options`` may be a callable, resolved when checked)."""

    options: Sequence[str] | Callable[[], Sequence[str]]
    what: str = ""

    def choices(self) -> tuple[str, ...]:
        opts = self.options() if callable(self.options) else self.options
        return tuple(opts)

    def describe(self) -> str:
        return "one of " + ", ".join(self.choices())

    def metavar(self) -> str:
        return "{" + ",".join(self.choices()) + "}"

    def coerce(self, name: str, v: Any) -> str:
        if not isinstance(v, str) or v not in self.choices():
            raise ConfigError(
                f"unknown {self.what or name} {v!r}: use one of {', '.join(self.choices())}"
            )
        return v


@dataclass(frozen=True, kw_only=True)
class Flag:
    """A boolean (``true/false/1/0/yes/no`` as text)."""

    def describe(self) -> str:
        return "true or false"

    def metavar(self) -> str:
        return "BOOL"

    def coerce(self, name: str, v: Any) -> bool:
        if isinstance(v, bool):
            return v
        if isinstance(v, str) and v.lower() in ("true", "false", "1", "0", "yes", "no"):
            return v.lower() in ("true", "1", "yes")
        raise ConfigError(f"{name} must be true or false, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class Sizes:
    """A list of layer widths, each in ``[1, hi]``, at most ``max_len`` of them."""

    hi: int = 65_536
    max_len: int = 16

    def describe(self) -> str:
        return f"a list of at most {self.max_len} integers in [1, {self.hi}]"

    def metavar(self) -> str:
        return "N"

    def coerce(self, name: str, v: Any) -> tuple[int, ...]:
        items: Any = v
        if isinstance(items, str):
            items = [s for s in items.replace(",", " ").split() if s]
        if not isinstance(items, list | tuple) or len(items) > self.max_len:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        one = Int(lo=1, hi=self.hi)
        try:
            return tuple(one.coerce(name, s) for s in items)
        except ConfigError:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}") from None


@dataclass(frozen=True, kw_only=True)
class Text:
    """Any string."""

    def describe(self) -> str:
        return "a string"

    def metavar(self) -> str:
        return "STR"

    def coerce(self, name: str, v: Any) -> str:
        if not isinstance(v, str):
            raise ConfigError(f"{name} must be a string, got {v!r}")
        if "\x00" in v:
            raise ConfigError(f"{name} must not contain NUL characters")
        return v


@dataclass(frozen=True, kw_only=True)
class EnvId:
    """An environment id (checked against the registry; aliases become the full id)."""

    def describe(self) -> str:
        return "an environment id"

    def metavar(self) -> str:
        return "ID"

    def coerce(self, name: str, v: Any) -> str:
        from optexp.envs.base import EnvError
        from optexp.envs.make import check_env_id, register_callable

        if callable(v):
            return register_callable(v)
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{name} must be an environment id string, got {v!r}")
        try:
            return check_env_id(v)
        except EnvError as e:
            raise ConfigError(str(e)) from None


@dataclass(frozen=True, kw_only=True)
class JsonObject:
    """A JSON object (dict of keyword arguments); given as JSON text on the command line."""

    def describe(self) -> str:
        return "a JSON object such as '{\"max_steps\": 500}'"

    def metavar(self) -> str:
        return "JSON"

    def coerce(self, name: str, v: Any) -> dict[str, Any]:
        x = v
        if isinstance(x, str):
            try:
                x = json.loads(x) if x.strip() else {}
            except json.JSONDecodeError as e:
                raise ConfigError(f"{name} must be {self.describe()}: {e.msg} in {v!r}") from None
        if not isinstance(x, dict):
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        try:
            json.dumps(x, allow_nan=False)
        except (TypeError, ValueError):
            raise ConfigError(f"{name} must hold only finite JSON values, got {v!r}") from None
        return dict(x)


Constraint = Int | Real | Choice | Flag | Sizes | Text | EnvId | JsonObject


def _doc(text: str, *, check: Constraint | None = None, **kw: Any) -> Any:
    """A field with its help text and its constraint."""
    return field(metadata={"help": text, "check": check}, **kw)


def _torsos() -> tuple[str, ...]:
    from optexp.models.torsos import torso_names

    return torso_names()


def _vec_envs() -> tuple[str, ...]:
    from optexp.envs.backends import backend_names

    return backend_names()


def _algorithms() -> tuple[str, ...]:
    from optexp.algos import ALGORITHMS, REGISTRY

    return (*ALGORITHMS, *(n for n in REGISTRY if n not in ALGORITHMS))


@dataclass(kw_only=True)
class TrainConfig:
    """Everything one training run depends on."""

    env: str = _doc(
        "environment: ContinuousCartPole-v0 (alias cartpole), a Gymnasium id, a custom "
        "'pkg.module:EnvId-v0' (Gymnasium's module:id) or 'pkg.module:make_env' (a callable "
        "returning a gymnasium.Env)",
        check=EnvId(),
        default=DEFAULT_ENV,
    )
    env_kwargs: dict[str, Any] = _doc(  # noqa: RUF009
        "keyword arguments for the environment's constructor",
        check=JsonObject(),
        default_factory=dict,
    )
    algo: str = _doc(
        "policy optimizer: trpo, npg, vpg, cem or cma (optexp.algos)",
        check=Choice(options=_algorithms, what="algorithm"),
        default="trpo",
    )
    sampling: str = _doc(
        "trpo/npg/vpg sampling: single_path (sec. 3.5.1) or vine (sec. 3.5.2)",
        check=Choice(options=("single_path", "vine")),
        default="single_path",
    )
    iters: int = _doc("policy iterations", check=Int(lo=1, hi=10**8), default=50)
    total_steps: int | None = _doc(
        "environment-step budget; sets iters = ceil(total_steps / steps_per_iter)",
        check=Int(lo=1, hi=10**12, optional=True),
        default=None,
    )
    max_env_steps: int | None = _doc(
        "stop after the iteration in which the run's environment steps reach this budget "
        "(iters stays the cap; for cem/cma, whose iterations take a varying number of steps)",
        check=Int(lo=1, hi=10**12, optional=True),
        default=None,
    )
    steps_per_iter: int = _doc(
        "environment steps per iteration (batch size; a multiple of num_envs)",
        check=Int(lo=1, hi=10**7),
        default=20000,
    )
    num_envs: int = _doc(
        "parallel environments in the vector env", check=Int(lo=1, hi=1024), default=20
    )
    vec_env: str = _doc(
        "vector-env backend (optexp.envs.backends): auto picks the best registered one for "
        "the task",
        check=Choice(options=_vec_envs, what="vector-env backend"),
        default="auto",
    )
    seed: int = _doc(
        "one seed for environments, sampling and initialization",
        check=Int(lo=0, hi=2**31 - 1),
        default=0,
    )
    out: str = _doc("run folder (default: runs/<env>-<algo>-s<seed>)", check=Text(), default="")
    gamma: float = _doc("discount γ", check=Real(lo=0.0, hi=1.0), default=0.99)
    lam: float = _doc("GAE λ (Eq. 26)", check=Real(lo=0.0, hi=1.0), default=0.97)
    max_kl: float = _doc(
        "trust region δ on the KL that --kl names (the mean, Eq. 14, or the max, Eq. 13)",
        check=Real(lo=0.0, hi=10.0, lo_open=True),
        default=0.01,
    )
    cg_iters: int = _doc("conjugate gradient iterations", check=Int(lo=1, hi=1000), default=10)
    cg_damping: float = _doc(
        "damping added to the Fisher matrix", check=Real(lo=0.0, hi=1e4), default=0.1
    )
    fvp_subsample: float = _doc(
        "fraction of the batch for Fisher-vector products",
        check=Real(lo=0.0, hi=1.0, lo_open=True),
        default=0.1,
    )
    fisher: str = _doc(
        "Fisher-vector product: analytic (JᵀMJ, Eq. 21), hessian (of the KL) or empirical "
        "(covariance of score gradients, sec. 3.6)",
        check=Choice(options=("analytic", "hessian", "empirical")),
        default="analytic",
    )
    kl: str = _doc(
        "trust-region divergence: mean (Eq. 14) or max over the batch's states (Eq. 13)",
        check=Choice(options=("mean", "max")),
        default="mean",
    )
    backtrack_ratio: float = _doc(
        "line-search shrink factor",
        check=Real(lo=0.0, hi=1.0, lo_open=True, hi_open=True),
        default=0.8,
    )
    max_backtracks: int = _doc("line-search tries", check=Int(lo=1, hi=100), default=10)
    normalize_advantages: bool = _doc(
        "standardize advantages per batch (a deviation from Eq. 35: centering changes the "
        "direction)",
        check=Flag(),
        default=True,
    )
    npg_step_size: float = _doc(
        "npg: the fixed step size 1/λ of θ + (1/λ) A⁻¹g (sec. 3.7)",
        check=Real(lo=0.0, hi=1e6, lo_open=True),
        default=3.0,
    )
    pg_optimizer: str = _doc(
        "vpg: adam or sgd (Algorithm 2)", check=Choice(options=("adam", "sgd")), default="adam"
    )
    pg_lr: float = _doc(
        "vpg: policy step size", check=Real(lo=0.0, hi=100.0, lo_open=True), default=0.1
    )
    pg_steps: int = _doc("vpg: gradient steps per batch", check=Int(lo=1, hi=10_000), default=1)
    vine_rollout_len: int = _doc(
        "vine: branch rollout length H (Table 2)", check=Int(lo=1, hi=10**6), default=50
    )
    vine_actions_per_state: int = _doc(
        "vine: actions K per rollout-set state (Table 2)", check=Int(lo=2, hi=1024), default=4
    )
    vine_q_values: int = _doc(
        "vine: Q-values per batch = rollout-set states × K (Table 2)",
        check=Int(lo=2, hi=10**7),
        default=500,
    )
    vine_trunk_len: int = _doc(
        "vine: trunk steps per environment per iteration", check=Int(lo=1, hi=10**7), default=1000
    )
    vine_branch_envs: int = _doc(
        "vine: parallel branch environments", check=Int(lo=2, hi=4096), default=32
    )
    vine_enumerate_max: int = _doc(
        "vine: discrete action spaces up to this size use every action (exact sum)",
        check=Int(lo=0, hi=4096),
        default=16,
    )
    vine_crn: bool = _doc(
        "vine: common random numbers across a state's branches", check=Flag(), default=True
    )
    population: int = _doc(
        "cem/cma: candidates per iteration, one episode each",
        check=Int(lo=2, hi=10**6),
        default=50,
    )
    elite_frac: float = _doc(
        "cem: elite fraction p (Algorithm 1)",
        check=Real(lo=0.0, hi=1.0, lo_open=True),
        default=0.2,
    )
    dfo_init_std: float = _doc(
        "cem/cma: initial search standard deviation",
        check=Real(lo=0.0, hi=1e6, lo_open=True),
        default=1.0,
    )
    cem_extra_var: float = _doc(
        "cem: initial extra variance Z_0 [SL06]", check=Real(lo=0.0, hi=1e6), default=1.0
    )
    cem_extra_decay_iters: int = _doc(
        "cem: iterations over which the extra variance falls to 0 [SL06]",
        check=Int(lo=1, hi=10**8),
        default=50,
    )
    cem_extra_decay_steps: int | None = _doc(
        "cem: environment steps over which the extra variance falls to 0 (replaces "
        "cem_extra_decay_iters when set: a schedule that ends within a step budget)",
        check=Int(lo=1, hi=10**12, optional=True),
        default=None,
    )
    policy_hidden: tuple[int, ...] = _doc(
        "policy hidden sizes; empty = linear", check=Sizes(), default=()
    )
    log_std_init: float = _doc(
        "initial log std of the Gaussian policy", check=Real(lo=-20.0, hi=5.0), default=0.0
    )
    vf_hidden: tuple[int, ...] = _doc("value-function hidden sizes", check=Sizes(), default=(20,))
    policy_torso: str = _doc(
        "policy network torso (optexp.models.torsos): mlp, or a registered one such as a CNN",
        check=Choice(options=_torsos, what="torso"),
        default="mlp",
    )
    vf_torso: str = _doc(
        "value-function network torso (optexp.models.torsos)",
        check=Choice(options=_torsos, what="torso"),
        default="mlp",
    )
    vf_target: str = _doc(
        "value-fit targets: td_lambda (V + GAE, sec. 4.5's footnote) or monte_carlo (the "
        "discounted return, Eq. 32)",
        check=Choice(options=("td_lambda", "monte_carlo")),
        default="td_lambda",
    )
    advantage: str = _doc(
        "single-path advantage estimator: gae (GAE(γ, λ) from V, Eq. 26) or returns (chapter "
        "3's Q̂, the discounted sum of future rewards along the trajectory, sec. 3.5.1, minus "
        "--baseline)",
        check=Choice(options=("gae", "returns")),
        default="gae",
    )
    baseline: str = _doc(
        "policy-gradient baseline: value_function (a fitted V: GAE's δ, or Q̂ − V with "
        "--advantage returns, Algorithm 2), time (sec. 4.6.3's 'No VF': the batch's mean return "
        "at each timestep; always on returns, no value function is fitted) or none (raw Q̂; "
        "needs --advantage returns)",
        check=Choice(options=("value_function", "time", "none")),
        default="value_function",
    )
    vf_fit: str = _doc(
        "value fitting: trust_region (Eq. 33-34) or adam",
        check=Choice(options=("trust_region", "adam")),
        default="trust_region",
    )
    vf_max_kl: float = _doc(
        "value trust region ε (Eq. 33)", check=Real(lo=0.0, hi=10.0, lo_open=True), default=0.1
    )
    vf_iters: int = _doc(
        "Adam epochs for value fitting (trust_region: one solve, as the thesis)",
        check=Int(lo=1, hi=10_000),
        default=5,
    )
    vf_cg_iters: int = _doc(
        "value trust region: conjugate gradient iterations", check=Int(lo=1, hi=1000), default=10
    )
    vf_damping: float = _doc(
        "value trust region: CG damping relative to the curvature scale 1/σ²",
        check=Real(lo=0.0, hi=1e4),
        default=1e-3,
    )
    vf_lr: float = _doc(
        "Adam step size for value fitting", check=Real(lo=0.0, hi=1.0, lo_open=True), default=1e-3
    )
    vf_batch_size: int = _doc(
        "Adam minibatch size for value fitting", check=Int(lo=1, hi=10**7), default=64
    )
    normalize_obs: bool = _doc("running observation normalization", check=Flag(), default=True)
    normalize_rewards: bool = _doc(
        "scale rewards by the running std of the discounted return", check=Flag(), default=False
    )
    obs_clip: float = _doc(
        "clip normalized observations to ±obs_clip",
        check=Real(lo=0.0, hi=1e6, lo_open=True),
        default=10.0,
    )
    checkpoint_every: int = _doc(
        "write a checkpoint every k iterations", check=Int(lo=1, hi=10**8), default=1
    )
    keep_checkpoints: int = _doc(
        "keep the newest k checkpoints (older ones are deleted)",
        check=Int(lo=1, hi=1000),
        default=3,
    )
    torch_threads: int = _doc(
        "torch intra-op threads (0 = torch's default)", check=Int(lo=0, hi=256), default=1
    )
    target_return: float | None = _doc(
        "stop once an iteration's mean return reaches this (default: off)",
        check=Real(optional=True),
        default=None,
    )
    progress: bool = _doc(
        "show the progress bar and per-iteration table", check=Flag(), default=True
    )

    def validate(
        self, *, inherited: dict[str, Any] | None = None, check_inert: bool = True
    ) -> TrainConfig:
        """Check and convert every field (one loop over the declared constraints), then the
        relations between fields; raise :class:`ConfigError` naming the first bad value.

        With ``check_inert`` a flag that the chosen algorithm does not read (:data:`INERT`) is
        refused when set to a value other than its field default, the environment's preset or
        ``inherited`` (the values of a named preset file): such a value is an explicit choice
        that would silently do nothing. Saved run folders are read with ``check_inert=False``
        (they were validated when they were made).
        """
        for f in fields(self):
            setattr(self, f.name, constraint(f.name).coerce(f.name, getattr(self, f.name)))
        if self.steps_per_iter % self.num_envs:
            lo = self.steps_per_iter // self.num_envs * self.num_envs
            hi = lo + self.num_envs
            alts = f"{lo} or {hi}" if lo > 0 else str(hi)
            raise ConfigError(
                f"steps_per_iter {self.steps_per_iter} cannot be split evenly over num_envs "
                f"{self.num_envs}: use a multiple of num_envs, e.g. {alts}"
            )
        if check_inert:
            self._check_inert(inherited or {})
        if self.kl == "max" and self.fisher == "empirical":
            raise ConfigError(
                "--kl max constrains every state's own KL, whose Hessian is the analytic Fisher: "
                "use --fisher analytic (or hessian) with --kl max"
            )
        if self.baseline == "none" and self.advantage == "gae":
            raise ConfigError(
                "--baseline none with --advantage gae: GAE's TD residuals need a value function; "
                "use --advantage returns (chapter 3's Q̂) or --baseline value_function"
            )
        if self.baseline == "time" and self.sampling == "vine":
            raise ConfigError(
                "baseline 'time' (No VF, sec. 4.6.3) is for single_path sampling: the vine "
                "estimates Q by rollouts and uses no baseline"
            )
        if self.total_steps is not None:
            self.iters = -(-self.total_steps // self.steps_per_iter)
            Int(lo=1, hi=10**8).coerce("iters (from total_steps)", self.iters)
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def _check_inert(self, inherited: dict[str, Any]) -> None:
        """One-line :class:`ConfigError` for an explicit value of a flag this run ignores."""
        preset = preset_for(self.env)
        for row in INERT:
            if self.algo not in row.algos or (row.unless_vine and self.sampling == "vine"):
                continue
            for name in row.fields:
                value = getattr(self, name)
                quiet = [_default(name), preset.get(name, _default(name))]
                if name in inherited:
                    quiet.append(_coerce(name, inherited[name]))
                if value in quiet:
                    continue
                flag = "--" + name.replace("_", "-")
                where = "--sampling single_path" if row.unless_vine else f"--algo {self.algo}"
                raise ConfigError(
                    f"{flag} {value!r} has no effect with {where} ({row.why}): leave {flag} at "
                    f"{quiet[1]!r}, or use {row.instead}"
                )


@dataclass(frozen=True, kw_only=True)
class Inert:
    """Fields that the built-in ``algos`` do not read (with ``unless_vine``: unless
    ``sampling`` is vine), why, and what would read them."""

    algos: tuple[str, ...]
    fields: tuple[str, ...]
    why: str
    instead: str
    unless_vine: bool = False


_PG = ("trpo", "npg", "vpg")
_POP = ("cem", "cma")
_LINE_SEARCH = ("kl", "max_kl", "backtrack_ratio", "max_backtracks")
_FISHER = ("fisher", "cg_iters", "cg_damping")
_CEM_ONLY = ("elite_frac", "cem_extra_var", "cem_extra_decay_iters", "cem_extra_decay_steps")
_VINE = tuple(f"vine_{k}" for k in ("rollout_len", "actions_per_state", "q_values", "trunk_len"))
# An explicit non-default value of one of these in its context is a ConfigError (it would do
# nothing). Left out on purpose: the value-function fields with cem/cma or vine and
# steps_per_iter with vine (Figure 4's cells carry them for every curve alike).
INERT: tuple[Inert, ...] = (
    Inert(
        algos=("npg", "vpg"),
        fields=_LINE_SEARCH,
        why="only trpo's line search and step length read the trust region; npg and vpg only "
        "log the mean and the max KL",
        instead="--algo trpo",
    ),
    Inert(
        algos=("vpg",),
        fields=(*_FISHER, "fvp_subsample"),
        why="vpg takes plain gradient steps: no Fisher products, no conjugate gradient",
        instead="--algo trpo or npg",
    ),
    Inert(
        algos=("trpo", "vpg", *_POP),
        fields=("npg_step_size",),
        why="only npg takes a fixed natural-gradient step",
        instead="--algo npg",
    ),
    Inert(
        algos=("trpo", "npg", *_POP),
        fields=("pg_optimizer", "pg_lr", "pg_steps"),
        why="only vpg takes first-order steps",
        instead="--algo vpg",
    ),
    Inert(
        algos=_POP,
        fields=(
            "sampling",
            *_LINE_SEARCH,
            *_FISHER,
            "advantage",
            "baseline",
            "vf_target",
            "vf_fit",
        ),
        why="population methods run one episode per candidate: no sampler, trust region, "
        "Fisher product, baseline or value function",
        instead="--algo trpo, npg or vpg",
    ),
    Inert(
        algos=_PG,
        fields=("population", "dfo_init_std", *_CEM_ONLY),
        why="only the population methods evaluate candidates",
        instead="--algo cem or cma",
    ),
    Inert(
        algos=("cma",),
        fields=_CEM_ONLY,
        why="CMA-ES adapts its own covariance: no elite fraction or extra variance",
        instead="--algo cem",
    ),
    Inert(
        algos=_PG,
        fields=(*_VINE, "vine_branch_envs", "vine_enumerate_max", "vine_crn"),
        why="the vine flags configure sec. 3.5.2's rollouts only",
        instead="--sampling vine",
        unless_vine=True,
    ),
)


FIELD_NAMES = tuple(f.name for f in fields(TrainConfig))
_FIELDS = {f.name: f for f in fields(TrainConfig)}


def _default(name: str) -> Any:
    f = _FIELDS[name]
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


@dataclass(frozen=True, kw_only=True)
class _ByType:
    """The fallback for a field that declares no constraint: its default's type, finite."""

    kind: type

    def describe(self) -> str:
        return f"a {self.kind.__name__}"

    def metavar(self) -> str:
        return self.kind.__name__.upper()

    def coerce(self, name: str, v: Any) -> Any:
        if self.kind is bool:
            return Flag().coerce(name, v)
        if self.kind is int:
            return Int(lo=-(2**62), hi=2**62).coerce(name, v)
        if self.kind is float:
            return Real().coerce(name, v)
        if self.kind is tuple:
            return Sizes().coerce(name, v)
        if not isinstance(v, self.kind):
            raise ConfigError(f"{name} must be of type {self.kind.__name__}, got {v!r}")
        return v


def constraint(name: str) -> Any:
    """The constraint object of field ``name`` (declared, or derived from its default)."""
    check = _FIELDS[name].metadata.get("check")
    return check if check is not None else _ByType(kind=type(_default(name)))


# Per-environment presets (applied under the config file and flags).
# Cart-pole: the thesis's linear policy and 20-unit value network (sec. 4.6.2).
# MuJoCo: 64-64 tanh networks with observation normalization, as in every strong published
# TRPO result (ANCHORS.md); CG 25 iterations on the full batch and 20 Adam epochs of minibatch
# 128 for V, as rl-baselines3-zoo's tuned TRPO (hyperparams/trpo.yml).
_MUJOCO = {
    "policy_hidden": (64, 64),
    "vf_hidden": (64, 64),
    "steps_per_iter": 2048,
    "num_envs": 8,
    "iters": 488,
    "lam": 0.95,
    "normalize_obs": True,
    "normalize_rewards": True,
    "cg_iters": 25,
    "fvp_subsample": 1.0,
    "vf_fit": "adam",
    "vf_iters": 20,
    "vf_batch_size": 128,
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
    # Ant: σ = e⁻¹ initially. At σ = 1 the control cost 0.5‖u‖² (≈ 2.1 a step) outweighs the +1
    # alive bonus and the policy learns to end episodes early (1M steps: 377 mean action; with
    # log σ = −1, 2881 on seed 0, BENCHMARKS.md). σ₀ = e⁻² lifts the training return at 1M
    # (2214 ± 58 against 1407 ± 43, 10 and 5 seeds) but not the mean action (2666 ± 77, level)
    # and slows later progress (2M steps, seeds 0-1: 2786, 3310 against 4452, 4524). λ = 0.8
    # instead of 0.95: 3452 ± 130 mean action over 21 seeds, against 2963 ± 118 at λ 0.9 (10 seeds,
    # Welch p = 0.01) and 2486 ± 148 at λ 0.95 (5 seeds); on seeds 1-2, λ 0.98, 0.95, 0.9, 0.85, 0.8
    # and 0.75 gave 1944, 2348, 3128, 3558, 3836 and 3418 (BENCHMARKS.md).
    "Ant-v5": {**_MUJOCO, "log_std_init": -1.0, "lam": 0.8},
    # Hopper: with observation and reward normalization the outcome over seeds is bimodal
    # (1M steps, mean action: 3658, 3730, 3659, 2863, 1926; over 2 envs 1597 ... 3717); with
    # neither, one environment, CG 15 and 10 V epochs (SB3-contrib's defaults) 9 of 10 seeds
    # land at 3318-3547, one at 2830 (3380 ± 66, BENCHMARKS.md). Observation normalization is
    # the harmful one: this preset with it gives 2457 ± 193 (5 seeds), with reward normalization
    # 3153 ± 220 (10 seeds: level, but two seeds at 2318 and 1510).
    "Hopper-v5": {
        **_MUJOCO,
        "num_envs": 1,
        "normalize_obs": False,
        "normalize_rewards": False,
        "cg_iters": 15,
        "vf_iters": 10,
    },
    # Swimmer: long-horizon credit assignment; λ 0.95 stalls at return ≈ 125, λ 0.99 reaches ≈ 355
    # (BENCHMARKS.md). CG 15 and 10 V epochs of 256: 355.1 ± 3.5 over 10 seeds (1M steps, mean
    # action; 8 of 10 at 358-360), where CG 25 and 20 epochs of 128 gave 343 ± 8 (5 seeds).
    "Swimmer-v5": {
        **_MUJOCO,
        "gamma": 0.9999,
        "lam": 0.99,
        "cg_iters": 15,
        "vf_iters": 10,
        "vf_batch_size": 256,
    },
}
# The thesis's 3D tasks (sec. 4.6.2): policy and value both tanh 100-50-25 with a linear output,
# the trust-region value fit (Eq. 33-34), γ = 0.995 and λ = 0.96 (the best λ of Figures 9-10),
# 50,000 steps per batch for the biped and 200,000 for the quadruped and standing up.
THESIS_3D_NETWORK: tuple[int, ...] = (100, 50, 25)
_THESIS_3D = {
    "policy_hidden": THESIS_3D_NETWORK,
    "vf_hidden": THESIS_3D_NETWORK,
    "gamma": 0.995,
    "lam": 0.96,
    "vf_fit": "trust_region",
    "normalize_obs": True,
    "num_envs": 20,
}
PRESETS.update(
    {
        "ThesisHumanoid-v0": {**_THESIS_3D, "steps_per_iter": 50_000, "iters": 1000},
        "ThesisAnt-v0": {**_THESIS_3D, "steps_per_iter": 200_000, "iters": 1000},
        "ThesisHumanoidStandup-v0": {**_THESIS_3D, "steps_per_iter": 200_000, "iters": 1000},
    }
)
# Any other Gymnasium id: 64-64 networks (the cart-pole's linear policy is no general default).
GENERIC_PRESET: dict[str, Any] = {
    "pg_lr": 3e-4,
    "policy_hidden": (64, 64),
    "vf_hidden": (64, 64),
    "steps_per_iter": 4000,
    "num_envs": 8,
    "iters": 100,
}


def preset_for(env: str) -> dict[str, Any]:
    """The preset of an environment id (``GENERIC_PRESET`` for ids without their own)."""
    from optexp.envs.make import canonical_env_id

    return PRESETS.get(canonical_env_id(env), GENERIC_PRESET)


def named_presets() -> dict[str, tuple[Path, str]]:
    """Preset files ``experiments/presets/<name>.toml``: ``{name: (path, description)}``.

    The description is the file's first comment line.
    """
    out: dict[str, tuple[Path, str]] = {}
    if PRESET_DIR.is_dir():
        for p in sorted(PRESET_DIR.glob("*.toml")):
            desc = ""
            for line in p.read_text(errors="replace").splitlines():
                if line.strip().startswith("#"):
                    desc = line.strip().lstrip("#").strip()
                    break
            out[p.stem] = (p, desc)
    return out


def resolve_config_file(name: str | Path) -> Path:
    """An existing path, or the file of a named preset; else one-line :class:`ConfigError`."""
    p = Path(name)
    if p.exists():
        return p
    presets = named_presets()
    if str(name) in presets:
        return presets[str(name)][0]
    names = ", ".join(presets) or "none"
    raise ConfigError(
        f"config file {str(name)!r} does not exist and is not a preset name (presets: {names}; "
        "see optexp presets)"
    )


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML or JSON file of config keys (or a named preset)."""
    p = resolve_config_file(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a folder, not a .toml or .json file")
    if p.suffix.lower() not in CONFIG_SUFFIXES:
        raise ConfigError(
            f"config file {str(p)!r} has an unsupported extension {p.suffix or '(none)'!r}: "
            "optexp reads .toml and .json"
        )
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read config file {str(p)!r}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text (binary content?)") from None
    if "\x00" in text:
        raise ConfigError(f"config file {str(p)!r} is not text (it contains NUL bytes)")
    try:
        data = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid JSON: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a table of keys")
    return data


# keys that older run folders may hold, and the field that replaced them
RENAMED = {"fvp": "fisher"}


def _renamed(values: dict[str, Any]) -> dict[str, Any]:
    values = dict(values)
    for old, new in RENAMED.items():
        if old in values:
            v = values.pop(old)
            values.setdefault(new, v)
    return values


def _check_keys(source: dict[str, Any], where: str) -> None:
    unknown = [k for k in source if k not in FIELD_NAMES]
    if unknown:
        import difflib

        close = difflib.get_close_matches(str(unknown[0]), FIELD_NAMES, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ConfigError(f"unknown config key {unknown[0]!r}{where}{hint}")


def _coerce(name: str, value: Any) -> Any:
    """Convert a file or keyword value to field ``name``'s type, or raise ConfigError."""
    return constraint(name).coerce(name, value)


def make_config(
    overrides: dict[str, Any] | None = None, config_file: str | Path | None = None
) -> TrainConfig:
    """Build and validate a config: defaults < env preset < ``config_file`` < ``overrides``.

    ``iters`` and ``total_steps`` are alternatives: giving both (in the file or the overrides)
    is an error; a preset's ``iters`` yields to an explicit ``total_steps``.
    """
    overrides = _renamed(dict(overrides or {}))
    file_values = _renamed(load_config_file(config_file) if config_file else {})
    _check_keys(file_values, f" in {str(config_file)!r}" if config_file else "")
    _check_keys(overrides, "")
    explicit = {**file_values, **overrides}
    if explicit.get("iters") is not None and explicit.get("total_steps") is not None:
        raise ConfigError("give iters or total_steps, not both")
    env = _coerce("env", explicit.get("env", DEFAULT_ENV))
    values: dict[str, Any] = {}
    for source in (preset_for(env), file_values, overrides):
        for k, v in source.items():
            values[k] = _coerce(k, v)
    if values.get("total_steps") is not None and "iters" not in explicit:
        values.pop("iters", None)
    named = config_file is not None and resolve_config_file(config_file).parent == PRESET_DIR
    return TrainConfig(**values).validate(inherited=file_values if named else None)


def config_from_dict(data: dict[str, Any], where: str) -> TrainConfig:
    """A config from a saved ``config.json`` (no presets: every value is as saved)."""
    data = _renamed(data)
    _check_keys(data, f" in {where}")
    return TrainConfig(**{k: _coerce(k, v) for k, v in data.items()}).validate(check_inert=False)
