"""The environment's options and the environment-id constraint."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from optexp.envs.backends import backend_names
from optexp.errors import ConfigError, EnvError
from optexp.options import Choice, Int, JsonObject, option

DEFAULT_ENV = "ContinuousCartPole-v0"


@dataclass(frozen=True, kw_only=True)
class EnvId:
    """An environment id (checked against the registry; aliases become the full id)."""

    def describe(self) -> str:
        return "an environment id"

    def metavar(self) -> str:
        return "ID"

    def coerce(self, name: str, v: Any) -> str:
        from optexp.envs.make import check_env_id, register_callable

        if callable(v):
            return register_callable(v)
        if not isinstance(v, str) or not v:
            raise ConfigError(f"{name} must be an environment id string, got {v!r}")
        try:
            return check_env_id(v)
        except EnvError as e:
            raise ConfigError(str(e)) from None


@dataclass(kw_only=True)
class EnvOptions:
    """The environment and its vector-env backend."""

    env: str = option(
        "environment: ContinuousCartPole-v0 (alias cartpole), a Gymnasium id, a custom "
        "'pkg.module:EnvId-v0' (Gymnasium's module:id) or 'pkg.module:make_env' (a callable "
        "returning a gymnasium.Env)",
        check=EnvId(),
        default=DEFAULT_ENV,
    )
    env_kwargs: dict[str, Any] = option(  # noqa: RUF009
        "keyword arguments for the environment's constructor",
        check=JsonObject(),
        default_factory=dict,
    )
    num_envs: int = option(
        "parallel environments in the vector env", check=Int(lo=1, hi=1024), default=20
    )
    vec_env: str = option(
        "vector-env backend (optexp.envs.backends): auto picks the best registered one for "
        "the task",
        check=Choice(options=backend_names, what="vector-env backend"),
        default="auto",
    )
