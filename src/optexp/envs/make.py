"""``make_env``: one constructor for the thesis's cart-pole and any Gymnasium environment id."""

from __future__ import annotations

import difflib
import importlib
import os
import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np

from optexp.envs.backends import register_backend, resolve_backend
from optexp.envs.base import StepResult, VecEnv
from optexp.envs.cartpole import ContinuousCartPole
from optexp.errors import EnvError, NonFiniteError

FLOAT32_MAX = float(np.finfo(np.float32).max)

ENV_ALIASES = {
    "ContinuousCartPole-v0": "ContinuousCartPole-v0",
    "cartpole": "ContinuousCartPole-v0",
}


class GymVecEnv:
    """Gymnasium's ``SyncVectorEnv`` behind :class:`VecEnv`, with same-step autoreset.

    (On 2 cores, pipes cost more than subprocesses gain, so the vector env is synchronous; a
    faster or distributed sampler replaces this class, not the algorithms.)
    """

    def __init__(
        self, *, make: Callable[[], gym.Env], num_envs: int, name: str = "the environment"
    ) -> None:
        self.name = name
        self.env = gym.vector.SyncVectorEnv(
            [make for _ in range(num_envs)],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )
        self.num_envs = num_envs
        self.single_observation_space = self.env.single_observation_space
        self.single_action_space = self.env.single_action_space
        space = self.single_action_space
        self._clip = (space.low, space.high) if isinstance(space, gym.spaces.Box) else None

    def reset(self, seed: int | None = None) -> np.ndarray:
        try:
            obs, _ = self.env.reset(seed=seed)
        except EnvError:
            raise
        except Exception as e:  # the environment's own code failed: one line, not a traceback
            raise env_failure(self.name, "reset()", e, self.single_observation_space) from None
        return obs

    def step(self, actions: np.ndarray) -> StepResult:
        if self._clip is not None:
            actions = np.clip(actions, *self._clip)
        try:
            obs, rew, term, trunc, info = self.env.step(actions)
        except EnvError:
            raise
        except Exception as e:
            raise env_failure(self.name, "step()", e, self.single_observation_space) from None
        rew = np.asarray(rew, dtype=np.float64)
        big = np.isfinite(rew) & (np.abs(rew) > FLOAT32_MAX)  # finite, but inf once in a batch
        if big.any():
            i = int(np.flatnonzero(big)[0])
            raise NonFiniteError(
                f"{self.name} returned a reward of {rew[i]:g} in sub-environment {i}: finite, but "
                "beyond float32's range (optexp's batches are float32: |reward| <= 3.4e38)"
            )
        done = term | trunc
        final_obs = obs
        if done.any():
            final_obs = obs.copy()
            for j in np.flatnonzero(done):
                final_obs[j] = info["final_obs"][j]
        return StepResult(obs, rew, term, trunc & ~term, final_obs)

    def get_state(self) -> dict[str, Any]:
        return {"envs": [_env_state(e) for e in self.env.envs]}

    def set_state(self, state: dict[str, Any]) -> None:
        for e, s in zip(self.env.envs, state["envs"], strict=True):
            _set_env_state(e, s)

    @property
    def max_episode_steps(self) -> int | None:
        """The time limit of one episode (None: the environment has none)."""
        spec = getattr(self.env.envs[0], "spec", None)
        n = getattr(spec, "max_episode_steps", None)
        if n is None:
            tl = _time_limit(self.env.envs[0])
            n = None if tl is None else tl._max_episode_steps
        return None if n is None else int(n)

    def supports_state_restore(self) -> bool:
        u = self.env.envs[0].unwrapped
        return (hasattr(u, "model") and hasattr(u, "data")) or hasattr(u, "state")

    def get_env_state(self, i: int) -> dict[str, Any]:
        return _env_state(self.env.envs[i])

    def set_env_state(self, i: int, state: dict[str, Any]) -> None:
        _set_env_state(self.env.envs[i], state)

    def close(self) -> None:
        self.env.close()


_warned_opaque: list[str] = []


def _time_limit(env: gym.Env) -> gym.wrappers.TimeLimit | None:
    while True:
        if isinstance(env, gym.wrappers.TimeLimit):
            return env
        if not hasattr(env, "env"):
            return None
        env = env.env


def _env_state(env: gym.Env) -> dict[str, Any]:
    u: Any = env.unwrapped  # its state attributes are probed below
    out: dict[str, Any] = {"rng": u.np_random.bit_generator.state}
    tl = _time_limit(env)
    if tl is not None:
        out["elapsed"] = tl._elapsed_steps
    if hasattr(u, "model") and hasattr(u, "data"):
        import mujoco

        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        buf = np.empty(mujoco.mj_stateSize(u.model, spec))
        mujoco.mj_getState(u.model, u.data, buf, spec)
        out["mujoco"] = buf
    elif hasattr(u, "state"):
        out["state"] = np.array(u.state, copy=True)
    elif callable(getattr(u, "get_state", None)) and callable(getattr(u, "set_state", None)):
        out["custom"] = u.get_state()  # a custom env's own get_state() / set_state(s)
    else:
        out["opaque"] = type(u).__name__
    return out


def _set_env_state(env: gym.Env, s: dict[str, Any]) -> None:
    u: Any = env.unwrapped  # written back through the attributes _env_state found
    u.np_random.bit_generator.state = s["rng"]
    tl = _time_limit(env)
    if tl is not None and "elapsed" in s:
        tl._elapsed_steps = s["elapsed"]
    if "mujoco" in s:
        import mujoco

        mujoco.mj_setState(u.model, u.data, s["mujoco"], mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(u.model, u.data)
    elif "state" in s:
        u.state = np.array(s["state"], copy=True)
    elif "custom" in s:
        u.set_state(s["custom"])
    elif "opaque" in s and not _warned_opaque:
        _warned_opaque.append(s["opaque"])
        sys.stderr.write(
            f"optexp: warning: {s['opaque']} has no `state` attribute and no get_state()/"
            "set_state(s) methods, so its episodes in progress were not saved: the resumed run "
            "is not bit-for-bit identical to an uninterrupted one\n"
        )


_CALLABLES: dict[str, Callable[..., gym.Env]] = {}


def register_callable(fn: Callable[..., gym.Env]) -> str:
    """The env string for a callable returning a ``gymnasium.Env``: ``"module:qualname"``.

    A module-level callable can be found again from the string in any process (so the run can be
    resumed from the command line); any other (a lambda, a local function) only in this process.
    """
    if not callable(fn):
        raise EnvError(f"env must be an id string or a callable returning a gymnasium.Env: {fn!r}")
    module = getattr(fn, "__module__", None) or "__main__"
    name = getattr(fn, "__qualname__", None) or type(fn).__name__
    key = f"{module}:{name}"
    if "<" in name:  # a lambda or local function: unique per object, found in this process only
        key = f"{key}#{id(fn):x}"
    _CALLABLES[key] = fn
    return key


def _resolve_module_attr(env_id: str) -> tuple[str, Any]:
    """``"pkg.mod:Name"``: import ``pkg.mod``; the Gymnasium id or callable it names."""
    if env_id in _CALLABLES:
        return "callable", _CALLABLES[env_id]
    module, _, name = env_id.partition(":")
    if not module or not name:
        raise EnvError(f"bad environment {env_id!r}: use 'pkg.module:EnvId-v0' or 'pkg.module:fn'")
    try:
        mod = importlib.import_module(module)
    except Exception as e:
        raise EnvError(
            f"cannot import module {module!r} for environment {env_id!r}: "
            f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
        ) from None
    if name in gym.registry:
        return "id", name
    obj: Any = mod
    for part in name.split("."):
        obj = getattr(obj, part, None)
    if obj is not None and callable(obj):
        return "callable", obj
    raise EnvError(
        f"module {module!r} registers no environment {name!r} and has no callable {name!r}"
    )


def canonical_env_id(env_id: str) -> str:
    """Resolve the alias (``cartpole``, a short Atari game name) without checking the id."""
    if env_id in ENV_ALIASES:
        return ENV_ALIASES[env_id]
    if env_id in gym.registry or "/" in env_id or ":" in env_id:
        return env_id
    from optexp.envs.atari_ids import resolve_alias

    return resolve_alias(env_id) or env_id


def check_env_id(env_id: str) -> str:
    """Return the canonical id, or raise :class:`EnvError` naming close matches.

    Accepted: ``ContinuousCartPole-v0`` (alias ``cartpole``), a registered Gymnasium id,
    ``pkg.module:EnvId-v0`` (Gymnasium's module:id: importing the module registers the id) and
    ``pkg.module:make_env`` (a callable returning a ``gymnasium.Env``).
    """
    if env_id in ENV_ALIASES:
        return ENV_ALIASES[env_id]
    if env_id in gym.registry:
        return env_id
    from optexp.envs.atari_ids import resolve_alias  # ALE/<Game>-v5 and short game names

    atari = resolve_alias(env_id)
    if atari is not None:
        return atari
    if ":" in env_id:
        _resolve_module_attr(env_id)
        return env_id
    known = [*ENV_ALIASES, *gym.registry.keys()]
    close = difflib.get_close_matches(env_id, known, n=3)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    raise EnvError(
        f"unknown environment id {env_id!r}: use ContinuousCartPole-v0, a Gymnasium id "
        f"such as CartPole-v1, Pendulum-v1, Hopper-v5, or pkg.module:EnvId{hint}"
    )


def _extra_for(env_id: str) -> str:
    """The optexp extra that installs ``env_id``'s dependencies."""
    try:
        entry = str(gym.spec(env_id).entry_point)
    except Exception:
        entry = ""
    for key, extra in (("box2d", "box2d"), ("mujoco", "mujoco")):
        if key in entry:
            return f"pip install 'optexp[{extra}]'"
    return "install the package named above"


def check_spaces(env_id: str, obs_space: gym.Space, act_space: gym.Space) -> None:
    """Raise :class:`EnvError` unless the spaces are ones optexp's policies support."""
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) >= 1):
        raise EnvError(
            f"{env_id}: observation space {obs_space} is not supported: optexp supports Box "
            "observations of any shape (the MLPs flatten them; wrap Dict/Tuple spaces with "
            "gymnasium.wrappers.FlattenObservation)"
        )
    if not isinstance(act_space, gym.spaces.Box | gym.spaces.Discrete | gym.spaces.MultiDiscrete):
        raise EnvError(
            f"{env_id}: action space {act_space} is not supported: optexp supports Box, "
            "Discrete and MultiDiscrete actions"
        )
    if isinstance(act_space, gym.spaces.Box) and len(act_space.shape) != 1:
        raise EnvError(f"{env_id}: action space {act_space} is not supported: need a flat Box")


NATIVE_CARTPOLE = "ContinuousCartPole-v0"


def _native_only(env_id: str) -> str | None:
    return None if env_id == NATIVE_CARTPOLE else "it runs only ContinuousCartPole-v0"


def _not_native(env_id: str) -> str | None:
    return "use --vec-env native (or auto)" if env_id == NATIVE_CARTPOLE else None


@register_backend(
    "native", supports=_native_only, auto=lambda env_id: env_id == NATIVE_CARTPOLE, priority=100
)
def make_native(env_id: str, num_envs: int, opts: dict[str, Any]) -> VecEnv:
    """The thesis's cart-pole, vectorized in numpy (:mod:`optexp.envs.cartpole`)."""
    try:
        return ContinuousCartPole(num_envs=num_envs, **opts)
    except TypeError as e:
        raise EnvError(f"bad option for ContinuousCartPole-v0: {e}") from None


@register_backend("gymnasium", supports=_not_native)
def make_gymnasium(canonical: str, num_envs: int, opts: dict[str, Any]) -> VecEnv:
    """Any Gymnasium id (or ``module:callable``) in a same-step-autoreset ``SyncVectorEnv``."""
    make: Callable[[], gym.Env]
    name = canonical
    if ":" in canonical and canonical not in gym.registry:
        kind, target = _resolve_module_attr(canonical)
        if kind == "callable":
            make = lambda: _checked_env(canonical, target(**opts))
        else:
            name = target
            make = lambda: gym.make(name, **opts)
    else:
        make = lambda: gym.make(name, **opts)
    try:
        return GymVecEnv(make=make, num_envs=num_envs, name=name)
    except gym.error.DependencyNotInstalled as e:
        msg = str(e).splitlines()[0]
        raise EnvError(f"{name} needs an optional dependency ({msg}); {_extra_for(name)}") from None
    except (ModuleNotFoundError, ImportError) as e:
        raise EnvError(f"{name} needs a missing module ({e}); {_extra_for(name)}") from None
    except TypeError as e:
        raise EnvError(f"bad option for {name}: {e}") from None
    except EnvError:
        raise
    except Exception as e:  # e.g. a broken GL backend fails MuJoCo's import
        first = str(e).splitlines()[0] if str(e) else ""
        hint = ""
        if "GL" in first or os.environ.get("MUJOCO_GL"):
            hint = f"; MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}: try MUJOCO_GL=egl"
        raise EnvError(f"{name} could not be created ({type(e).__name__}: {first}){hint}") from None


def make_env(
    env_id: str,
    num_envs: int = 1,
    seed: int | None = None,
    *,
    backend: str = "auto",
    restorable: bool = False,
    **opts: Any,
) -> VecEnv:
    """Build ``num_envs`` copies of ``env_id`` as one :class:`VecEnv`, reset with ``seed``.

    Args:
        env_id: see :func:`check_env_id`.
        num_envs: number of parallel copies ``N``.
        seed: seeds the reset (copy i of a Gymnasium vector env gets ``seed + i``).
        backend: the vector-env backend (:mod:`optexp.envs.backends`; ``auto`` picks one).
        restorable: under ``auto``, pick a backend that saves and restores its copies (vine).
        **opts: passed to the environment's constructor (e.g. ``max_steps``, ``hide_velocities``
            for the cart-pole, or Gymnasium keyword arguments; ``--env-kwargs`` on the CLI).
    """
    if num_envs < 1:
        raise EnvError(f"num_envs must be a positive integer, got {num_envs}")
    canonical = check_env_id(env_id)
    env = resolve_backend(canonical, backend, restorable=restorable).make(canonical, num_envs, opts)
    try:
        check_spaces(canonical, env.single_observation_space, env.single_action_space)
    except EnvError:
        env.close()
        raise
    try:
        env.reset(seed=seed)
    except BaseException:
        env.close()
        raise
    return env


def env_failure(name: str, what: str, e: Exception, obs_space: gym.Space) -> EnvError:
    """One line for an exception raised inside an environment's ``reset``/``step`` (gymnasium's
    vector env raises while storing an observation that does not fit the declared space, or a
    reward that is not a number), naming the environment and what it got wrong."""
    first = (str(e).splitlines() or [""])[0][:200]
    hint = ""
    if isinstance(e, ValueError) and "shape" in first:
        hint = f" (its observation does not match its observation_space {obs_space})"
    elif isinstance(e, ValueError | TypeError) and ("float" in first or "number" in first):
        hint = " (its reward must be a number)"
    return EnvError(f"{name}: {what} raised {type(e).__name__}: {first}{hint}")


def _checked_env(env_id: str, env: Any) -> gym.Env:
    if not isinstance(env, gym.Env):
        raise EnvError(f"{env_id} returned {type(env).__name__}, not a gymnasium.Env")
    return env
