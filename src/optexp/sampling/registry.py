"""The sampler registry (``--sampling``): each sample source declares its options, whether it fits
a value function, how many environment steps one iteration costs and how it is built.

Adding a sampler is one new file that calls :func:`register_sampler` plus its module name in
:data:`BUILTIN_MODULES`. The config layer reads the options (which keys a run owns), the wiring
(:mod:`optexp.run.build`) calls ``build``, the trainer reads ``max_steps`` to keep
``--total-steps`` exact.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from optexp.errors import ConfigError

# modules whose import registers the built-in samplers (one line per sampler file)
BUILTIN_MODULES: tuple[str, ...] = ("optexp.sampling.gae", "optexp.sampling.vine")


@dataclass(frozen=True, kw_only=True)
class SamplerSpec:
    """One registered sample source.

    Attributes:
        name: the ``--sampling`` value.
        options: the options dataclasses it reads (their keys are owned when it is selected).
        uses_value_function: ``cfg -> bool``: whether it fits V (then ``ValueOptions`` are owned).
        unread: ``cfg -> keys`` of its own options that this configuration does not read (e.g.
            ``lam`` under the time baseline).
        max_steps: ``(cfg, source) -> int``: the most environment steps one iteration of the
            built source takes (exact for single path); the trainer never starts an iteration
            that could pass ``--total-steps``.
        build: ``(cfg, env, normalizer, vf) -> SampleSource``.
    """

    name: str
    options: tuple[type, ...]
    uses_value_function: Callable[[Any], bool]
    max_steps: Callable[[Any, Any], int]
    build: Callable[..., Any]
    unread: Callable[[Any], tuple[str, ...]] = lambda cfg: ()


SAMPLERS: dict[str, SamplerSpec] = {}


def register_sampler(spec: SamplerSpec) -> SamplerSpec:
    """Make ``spec`` selectable as ``--sampling spec.name``."""
    if spec.name in SAMPLERS:
        raise ValueError(f"sampler {spec.name!r} is registered twice")
    SAMPLERS[spec.name] = spec
    return spec


def load_builtin_samplers() -> None:
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)


def sampler_names() -> tuple[str, ...]:
    load_builtin_samplers()
    return tuple(SAMPLERS)


def get_sampler(name: str) -> SamplerSpec:
    load_builtin_samplers()
    if name not in SAMPLERS:
        raise ConfigError(f"unknown sampler {name!r}: use one of {', '.join(SAMPLERS)}")
    return SAMPLERS[name]
