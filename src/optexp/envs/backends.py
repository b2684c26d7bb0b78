"""The vector-environment backend registry (``--vec-env``).

A backend turns an environment id into a :class:`~optexp.envs.base.VecEnv` of ``N`` copies. The
built-in ones: ``gymnasium`` (Gymnasium's ``SyncVectorEnv``; any id), ``native`` (the
thesis's cart-pole, vectorized in numpy) and ``batch`` (Gymnasium's MuJoCo v5 tasks on a threaded
``mujoco.batch.Batch``, :mod:`optexp.envs.mujoco_batch`). ``auto`` (the default) takes, for each
id, the registered backend with the highest priority whose ``auto`` test accepts the id, else
``gymnasium``. A backend that cannot run a task it was asked for explicitly is refused with one
line; under ``auto`` such a backend is skipped.

Adding a backend is one new file with an ``@register_backend(...)`` factory plus its module
name in :data:`BUILTIN_MODULES` (or an import of the file before the run is built)::

    @register_backend("mine", supports=lambda env_id: None if env_id.startswith("My") else "...")
    def make_mine(env_id: str, num_envs: int, opts: dict[str, Any]) -> VecEnv: ...
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from optexp.envs.base import VecEnv
from optexp.errors import EnvError

MakeFn = Callable[[str, int, dict[str, Any]], VecEnv]

# modules whose import registers the built-in backends (one line per backend file)
BUILTIN_MODULES: tuple[str, ...] = (
    "optexp.envs.make",
    "optexp.envs.mujoco_batch",
    "optexp.envs.atari",
    "optexp.envs.atari_clone",
)


def _always(env_id: str) -> str | None:
    return None


def _never(env_id: str) -> bool:
    return False


@dataclass(frozen=True, kw_only=True)
class Backend:
    """One registered backend.

    Attributes:
        name: the ``--vec-env`` value.
        make: ``(env_id, num_envs, env_kwargs) -> VecEnv`` (not yet reset).
        supports: ``env_id -> None`` if it can run the id, else the reason it cannot (one line).
        auto: whether ``--vec-env auto`` should pick it for the id.
        priority: among backends whose ``auto`` accepts an id, the highest wins.
        restorable: whether its copies save and restore states one at a time (vine
            sampling); when a restorable env is asked for, ``auto`` skips backends that declare
            False (None: not declared, the env's ``supports_state_restore`` decides later).
    """

    name: str
    make: MakeFn
    supports: Callable[[str], str | None] = _always
    auto: Callable[[str], bool] = _never
    priority: int = 0
    restorable: bool | None = None


BACKENDS: dict[str, Backend] = {}


def register_backend(
    name: str,
    *,
    supports: Callable[[str], str | None] = _always,
    auto: Callable[[str], bool] = _never,
    priority: int = 0,
    restorable: bool | None = None,
) -> Callable[[MakeFn], MakeFn]:
    """Decorator: register ``make`` as the backend ``name``."""

    def deco(make: MakeFn) -> MakeFn:
        if name in BACKENDS or name == "auto":
            raise ValueError(f"vector-env backend {name!r} is registered twice (or is 'auto')")
        BACKENDS[name] = Backend(
            name=name,
            make=make,
            supports=supports,
            auto=auto,
            priority=priority,
            restorable=restorable,
        )
        return make

    return deco


def load_builtin_backends() -> None:
    """Import the modules that register the built-in backends (once)."""
    for mod in BUILTIN_MODULES:
        importlib.import_module(mod)


def backend_names() -> tuple[str, ...]:
    """The values ``--vec-env`` accepts: ``auto`` and every registered backend."""
    load_builtin_backends()
    return ("auto", *BACKENDS)


def resolve_backend(env_id: str, requested: str = "auto", *, restorable: bool = False) -> Backend:
    """The backend that builds ``env_id``: ``requested``, or under ``auto`` the best one (with
    ``restorable``, the best one among those not registered as unable to restore)."""
    load_builtin_backends()
    if requested == "auto":
        ranked = sorted(
            (
                b
                for b in BACKENDS.values()
                if b.auto(env_id)
                and b.supports(env_id) is None
                and not (restorable and b.restorable is False)
            ),
            key=lambda b: -b.priority,
        )
        return ranked[0] if ranked else BACKENDS["gymnasium"]
    if requested not in BACKENDS:
        raise EnvError(
            f"unknown vector-env backend {requested!r}: use one of {', '.join(backend_names())}"
        )
    b = BACKENDS[requested]
    why = b.supports(env_id)
    if why is not None:
        raise EnvError(f"--vec-env {requested} cannot run {env_id}: {why}")
    return b
