"""The run's config, assembled from the selected components' options; validated in one place.

Each component declares its own options beside its code (:mod:`optexp.options` has the
constraint types): the run (:class:`~optexp.config.run_options.RunOptions`), the environment
(:class:`~optexp.envs.options.EnvOptions`), the policy (``models.actor.PolicyOptions``), the
value function (``models.values.ValueOptions``), each sampler (``sampling.gae``,
``sampling.vine``) and each algorithm (``algos.*``). :class:`TrainConfig` is their union with the
same flat key names as before, so ``config.json``, TOML presets, CLI flags and experiment cells
are unchanged. CLI flags (``--max-kl``), config-file keys (``max_kl``) and Python keywords
(``optexp.train(max_kl=...)``) are all generated from these fields.

Ownership: :func:`owned_keys` says which component reads each key for a given algorithm and
sampler (from the registries: an algorithm declares ``options`` and whether it uses a sampler; a
sampler its options and whether it fits a value function). An explicit value for a key that no
selected component owns is refused with one line naming its owner (this replaces the old
hand-written table of inert flags). Precedence: field defaults < the (algorithm, environment)
preset (:mod:`optexp.config.presets`) < config file < explicit flags; preset values that the run
does not read are dropped.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, cast

from optexp.algos.base import algorithm_names, get_algorithm
from optexp.algos.cem import CEMOptions
from optexp.algos.npg import NPGOptions
from optexp.algos.policy_gradient import PolicyGradientOptions
from optexp.algos.population import PopulationOptions
from optexp.algos.problem import FisherOptions
from optexp.algos.trpo import TrustRegionOptions
from optexp.algos.vpg import VPGOptions
from optexp.config.files import (
    CONFIG_SUFFIXES,
    PRESET_DIR,
    load_config_file,
    named_presets,
    resolve_config_file,
)
from optexp.config.presets import THESIS_3D_NETWORK, all_presets, generic_preset
from optexp.config.presets import preset_for as _preset_for
from optexp.config.run_options import RunOptions
from optexp.envs.options import DEFAULT_ENV, EnvId, EnvOptions
from optexp.errors import ConfigError
from optexp.models.actor import PolicyOptions
from optexp.models.values import ValueOptions
from optexp.options import (
    Choice,
    Flag,
    Int,
    JsonObject,
    Real,
    Sizes,
    Text,
    constraint_of,
    field_default,
)
from optexp.sampling.gae import SinglePathOptions
from optexp.sampling.registry import get_sampler
from optexp.sampling.vine import VineOptions

__all__ = [
    "CONFIG_SUFFIXES",
    "DEFAULT_ENV",
    "FIELD_NAMES",
    "GENERIC_PRESET",
    "PRESETS",
    "PRESET_DIR",
    "RESUMABLE",
    "THESIS_3D_NETWORK",
    "Choice",
    "ConfigError",
    "EnvId",
    "Flag",
    "Int",
    "JsonObject",
    "Real",
    "Sizes",
    "Text",
    "TrainConfig",
    "config_from_dict",
    "constraint",
    "load_config_file",
    "make_config",
    "named_presets",
    "owned_keys",
    "owned_only",
    "preset_for",
    "resolve_config_file",
]

# The run's own, the environment's and the policy's options are read by every run.
ALWAYS: tuple[type, ...] = (RunOptions, EnvOptions, PolicyOptions)


@dataclass(kw_only=True)
class TrainConfig(  # fields in reverse base order: the run's first, CEM's last
    CEMOptions,
    PopulationOptions,
    VPGOptions,
    NPGOptions,
    TrustRegionOptions,
    FisherOptions,
    PolicyGradientOptions,
    VineOptions,
    SinglePathOptions,
    ValueOptions,
    PolicyOptions,
    EnvOptions,
    RunOptions,
):
    """Everything one training run depends on: the union of every component's options."""

    def validate(
        self, *, inherited: dict[str, Any] | None = None, check_inert: bool = True
    ) -> TrainConfig:
        """Check and convert every field (one loop over the declared constraints), then the
        relations between fields; raise :class:`ConfigError` naming the first bad value.

        With ``check_inert`` a key that no selected component reads (:func:`owned_keys`) is
        refused when set to a value other than its field default, the preset or ``inherited``
        (the values of a named preset file): such a value is an explicit choice that would
        silently do nothing. Saved run folders are read with ``check_inert=False`` (they were
        validated when they were made).
        """
        for f in fields(self):
            setattr(self, f.name, constraint(f.name).coerce(f.name, getattr(self, f.name)))
        if check_inert:
            self._check_inert(inherited or {})
        if "steps_per_iter" in owned_keys(self) and self.steps_per_iter % self.num_envs:
            lo = self.steps_per_iter // self.num_envs * self.num_envs
            hi = lo + self.num_envs
            alts = f"{lo} or {hi}" if lo > 0 else str(hi)
            raise ConfigError(
                f"steps_per_iter {self.steps_per_iter} cannot be split evenly over num_envs "
                f"{self.num_envs}: use a multiple of num_envs, e.g. {alts}"
            )
        if self.backend == "ray" and "backend" in owned_keys(self) and self.workers > self.num_envs:
            raise ConfigError(
                f"--workers {self.workers} is more than num_envs {self.num_envs} (each Ray "
                "worker steps at least one environment): lower --workers or raise --num-envs"
            )
        if self.kl == "max" and self.fisher == "empirical":
            raise ConfigError(
                "--kl max constrains every state's own KL, whose Hessian is the analytic Fisher: "
                "use --fisher analytic (or hessian) with --kl max"
            )
        if self.baseline == "none" and self.advantage == "gae" and self.sampling != "vine":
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
            self.iters = iters_for_budget(self)
        return self

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def _check_inert(self, inherited: dict[str, Any]) -> None:
        """One-line :class:`ConfigError` for an explicit value of a key this run ignores."""
        owned = owned_keys(self)
        preset = _preset_for(self.env, self.algo)
        for f in fields(self):
            name = f.name
            if name in owned:
                continue
            value = getattr(self, name)
            quiet = [_default(name), preset.get(name, _default(name))]
            if name in inherited:
                quiet.append(_coerce(name, inherited[name]))
            if value in quiet:
                continue
            raise ConfigError(unowned_message(self, name, value, quiet[0]))


FIELD_NAMES = tuple(f.name for f in fields(TrainConfig))
_FIELDS = {f.name: f for f in fields(TrainConfig)}
# Fields that may change on --resume: they do not change what the next iteration computes.
RESUMABLE = tuple(f.name for f in fields(TrainConfig) if f.metadata.get("resumable"))


def _default(name: str) -> Any:
    return field_default(_FIELDS[name])


def constraint(name: str) -> Any:
    """The constraint object of field ``name`` (declared, or derived from its default)."""
    return constraint_of(_FIELDS[name])


def _keys(*classes: type) -> set[str]:
    return {f.name for c in classes for f in fields(c)}


def owners() -> dict[str, str]:
    """Key -> the component that declares it (for messages and docs)."""
    out: dict[str, str] = {}
    for base in TrainConfig.__mro__[::-1]:
        if base is TrainConfig or not dataclasses.is_dataclass(base):
            continue
        for f in fields(base):
            out.setdefault(f.name, base.__name__)
    return out


def owned_keys(cfg: Any) -> dict[str, str]:
    """The keys the run's selected components read -> the component (option class) that owns
    each, for ``cfg``'s algorithm and sampler (and, for the single-path sampler, baseline)."""
    algo = get_algorithm(cfg.algo)
    classes: list[type] = [*ALWAYS, *getattr(algo, "options", ())]
    unread: set[str] = set()
    if getattr(algo, "uses_sampler", False):
        spec = get_sampler(cfg.sampling)
        classes += spec.options
        if spec.uses_value_function(cfg):
            classes.append(ValueOptions)
        unread = set(spec.unread(cfg))
    else:
        unread = {"sampling"}
    for c in classes:  # an options class may say which of its keys this configuration skips
        skip = getattr(c, "unread_keys", None)
        if callable(skip):
            unread |= set(skip(cfg))
    who = owners()
    return {k: who.get(k, "?") for c in classes for k in _keys(c) if k not in unread}


def owned_only(values: dict[str, Any]) -> dict[str, Any]:
    """The keys of ``values`` that a run of its algorithm / sampler / baseline reads (an
    experiment grid's cells carry some keys for every curve alike; each run takes its own)."""
    owned = owned_keys(_probe(values))
    return {k: v for k, v in values.items() if k in owned}


def _probe(values: dict[str, Any]) -> TrainConfig:
    """A config with ``values`` (field defaults elsewhere), for asking which keys a run reads.
    Every value goes in, not only the selectors: an options class may skip keys on another key
    (``obs_norm_absorb`` is read only with ``obs_norm_preserve``)."""
    return TrainConfig(**{k: _coerce(k, v) for k, v in values.items() if k in _FIELDS})


def unowned_message(cfg: Any, name: str, value: Any, default: Any) -> str:
    """The one-line refusal of an explicit ``name`` that this run does not read."""
    flag = "--" + name.replace("_", "-")
    owner = owners().get(name, "?")
    algo = get_algorithm(cfg.algo)
    if getattr(algo, "uses_sampler", False):
        ctx = f"--algo {cfg.algo} --sampling {cfg.sampling}"
        if cfg.sampling == "single_path":
            ctx += f" --baseline {cfg.baseline}"
    else:
        ctx = f"--algo {cfg.algo}"
    readers = [
        n
        for n in algorithm_names()
        if any(name in _keys(c) for c in getattr(get_algorithm(n), "options", ()))
    ]
    hint = f"; it is read by --algo {' / '.join(readers)}" if readers else ""
    if name in ("workers", "ray_address") and getattr(cfg, "backend", "local") == "local":
        hint = "; it is read with --backend ray"
    if name in ("obs_norm_preserve", "obs_norm_absorb") and not getattr(cfg, "normalize_obs", True):
        hint = "; it is read with --normalize-obs (there are no statistics to move)"
    elif name == "obs_norm_absorb" and not getattr(cfg, "obs_norm_preserve", False):
        hint = "; it is read with --obs-norm-preserve (single path)"
    elif name == "obs_norm_absorb" and not getattr(cfg, "adv_scale_floor", 0.02) > 0.0:
        hint = "; it is read with --adv-scale-floor > 0 (floor takes the floor's share)"
    return (
        f"{flag} {value!r} has no effect with {ctx}: no selected component reads it (it "
        f"belongs to {owner}){hint}; leave it at {default!r}"
    )


def iters_for_budget(cfg: Any) -> int:
    """The iteration cap for ``total_steps``: exact for single path (⌊budget / batch⌋); an upper
    bound otherwise, where the trainer stops before an iteration that could pass the budget."""
    algo = get_algorithm(cfg.algo)
    if getattr(algo, "uses_sampler", False) and cfg.sampling == "single_path":
        n = cfg.total_steps // cfg.steps_per_iter
        if n < 1:
            raise ConfigError(
                f"total_steps {cfg.total_steps} is less than one iteration (steps_per_iter "
                f"{cfg.steps_per_iter}): raise --total-steps or lower --steps-per-iter"
            )
        return cast(int, Int(lo=1, hi=10**8).coerce("iters (from total_steps)", n))
    # an upper bound from the fewest steps an iteration can take: the vine's trunk (T·N), or
    # one step per candidate; the trainer's budget check stops the run before it
    least = cfg.vine_trunk_len * cfg.num_envs if cfg.sampling == "vine" else cfg.population
    if not getattr(algo, "uses_sampler", False):
        least = cfg.population
    elif cfg.sampling != "vine":
        least = 1  # another sampler: no lower bound known
    return max(1, min(10**8, cfg.total_steps // max(1, least)))


def preset_for(env: str, algo: str | None = None) -> dict[str, Any]:
    """The preset of an environment id (and algorithm): see :mod:`optexp.config.presets`."""
    from optexp.envs.make import canonical_env_id

    return _preset_for(canonical_env_id(env), algo)


PRESETS: dict[str, dict[str, Any]] = all_presets()
GENERIC_PRESET: dict[str, Any] = generic_preset()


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
    algo = _coerce("algo", explicit.get("algo", _default("algo")))
    full_preset = preset_for(env, algo)
    # the keys the run will read, with the values it will have
    owned = owned_keys(_probe({**full_preset, **explicit}))
    preset = {k: v for k, v in full_preset.items() if k in owned}
    for source in (preset, file_values, overrides):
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
