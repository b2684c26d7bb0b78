"""``--vec-env batch``: Gymnasium's MuJoCo v5 tasks on ``mujoco.batch.Batch`` (threaded).

One ``mujoco.batch.Batch(model, nsim=N, nthread=T)`` steps the ``N`` simulations on a thread pool
with the GIL released, bit-identical to a loop of ``mj_step`` over one ``MjData`` each. What a
Gymnasium v5 task does besides ``mj_step`` (observation, reward, termination, reset noise) is
reproduced here in vectorized numpy, operation for operation, so that a seed gives the same
episodes as ``--vec-env gymnasium``: sub-environment ``i`` of ``reset(seed=s)`` draws its reset
noise from ``gymnasium.utils.seeding.np_random(s + i)``, as ``SyncVectorEnv`` seeds it, and the
time limit is the id's ``max_episode_steps``. The task's parameters (weights, ranges, noise scale,
frame skip, ``xml_file``, ``--env-kwargs``) are read from one reference ``gym.make(id, **kwargs)``,
so any keyword argument Gymnasium accepts is honoured.

Tasks whose reward or observation reads contact forces (``cfrc_ext``: Ant, Humanoid,
HumanoidStandup) need ``mj_rnePostConstraint`` after the step, as Gymnasium calls it; the batch is
then persistent (one ``MjData`` per simulation) and each simulation's data is copied out for it.

Tested transition by transition against Gymnasium (``tests/test_mujoco_batch.py``).
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.utils import seeding

from optexp.envs.backends import register_backend
from optexp.envs.base import StepResult, VecEnv
from optexp.envs.mujoco_tasks import TASKS, Rows, _Sim
from optexp.errors import EnvError

# the wrappers gym.make puts around these tasks; any other (a spec's additional wrapper) refuses
_PLAIN_WRAPPERS = ("TimeLimit", "OrderEnforcing", "PassiveEnvChecker")


def _has_batch() -> bool:
    try:
        import mujoco.batch  # noqa: F401
    except ImportError:
        return False
    return True


def default_threads(num_envs: int) -> int:
    """Threads for the batch: the CPUs this process may use, at most one per simulation."""
    try:
        cpus = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(cpus, num_envs))


class MujocoBatchVecEnv:
    """``N`` copies of a Gymnasium MuJoCo v5 task on one ``mujoco.batch.Batch``.

    Same contract as :class:`~optexp.envs.make.GymVecEnv`: same-step autoreset with
    ``final_obs``, actions clipped to the bounds, ``float64`` rewards, ``truncated`` only where not
    ``terminated``; sub-environment states in the same format (``rng``, ``elapsed``, ``mujoco``:
    the ``mjSTATE_INTEGRATION`` vector).
    """

    def __init__(
        self,
        *,
        env_id: str,
        num_envs: int,
        opts: dict[str, Any] | None = None,
        nthread: int | None = None,
    ) -> None:
        import mujoco
        from mujoco.batch import Batch

        if env_id not in TASKS:
            raise EnvError(f"--vec-env batch cannot run {env_id}: {_why_not(env_id)}")
        cls_path, task_cls = TASKS[env_id]
        try:
            ref = gym.make(env_id, **(opts or {}))
        except TypeError as e:
            raise EnvError(f"bad option for {env_id}: {e}") from None
        u = ref.unwrapped
        got = f"{type(u).__module__}.{type(u).__qualname__}"
        if got != cls_path:
            ref.close()
            raise EnvError(f"--vec-env batch cannot run {env_id}: it is {got}, not {cls_path}")
        w: Any = ref
        while w is not u:
            if type(w).__name__ not in _PLAIN_WRAPPERS:
                ref.close()
                raise EnvError(
                    f"--vec-env batch cannot run {env_id}: wrapper {type(w).__name__} "
                    "is not reproduced; use --vec-env gymnasium"
                )
            w = w.env
        if u.render_mode is not None:
            ref.close()
            raise EnvError("--vec-env batch does not render; use --vec-env gymnasium")
        self._ref = ref
        self.model = u.model
        self.task = task_cls(u)
        self.frame_skip = int(u.frame_skip)
        spec = ref.spec
        self.max_steps = spec.max_episode_steps if spec is not None else None
        self.num_envs = num_envs
        self.single_observation_space = u.observation_space
        self.single_action_space = u.action_space
        space = self.single_action_space
        self._low, self._high = space.low, space.high
        self.nthread = nthread or default_threads(num_envs)
        task = self.task
        self.batch = Batch(self.model, nsim=num_envs, nthread=self.nthread, persistent=task.cfrc)
        self.sim = _Sim(self.batch, task.fields, task.cfrc)
        self._datas = [mujoco.MjData(self.model) for _ in range(num_envs)] if task.cfrc else []
        self._rne: Callable[..., None] = mujoco.mj_rnePostConstraint
        self.rngs: list[np.random.Generator | None] = [None] * num_envs
        self.elapsed = np.zeros(num_envs, dtype=np.int64)
        self._all = np.arange(num_envs)
        self._obs: np.ndarray | None = None

    # -- resets ----------------------------------------------------------------------------
    def _rng(self, i: int) -> np.random.Generator:
        r = self.rngs[i]
        if r is None:  # gym.Env.np_random: made on first use from fresh entropy
            r, _ = seeding.np_random()
            self.rngs[i] = r
        return r

    def _reset_rows(self, rows: Rows) -> np.ndarray:
        """mj_resetData, then reset_model's draws, set_state (mj_forward); the rows' obs."""
        import mujoco

        b, sim = self.batch, self.sim
        b.reset(rows, stage=mujoco.mjtStage.mjSTAGE_NONE.value)
        for i in rows:
            qpos, qvel = self.task.sample_reset(self._rng(int(i)))
            sim.qpos[i] = qpos
            sim.qvel[i] = qvel
        b.forward(rows)
        if sim.cfrc is not None:
            sim.cfrc[rows] = 0.0
        self.elapsed[rows] = 0
        return self.task.obs(sim, rows)

    def reset(self, seed: int | None = None) -> np.ndarray:
        if seed is not None:
            for i in range(self.num_envs):
                self.rngs[i], _ = seeding.np_random(seed + i)
        obs = self._reset_rows(self._all)
        self._obs = obs
        return obs

    # -- steps -----------------------------------------------------------------------------
    def step(self, actions: np.ndarray) -> StepResult:
        if np.shape(actions) != (self.num_envs, *self.single_action_space.shape):
            raise EnvError(
                f"actions of shape {np.shape(actions)}: expected "
                f"{(self.num_envs, *self.single_action_space.shape)}"
            )
        actions = np.clip(actions, self._low, self._high)
        sim, task = self.sim, self.task
        before = task.before(sim)
        sim.ctrl[:] = actions
        self.batch.step(nstep=self.frame_skip)
        if sim.cfrc is not None:  # Gymnasium: mj_rnePostConstraint after mj_step
            for i, d in enumerate(self._datas):
                self.batch.get_data(i, d)
                self._rne(self.model, d)
                sim.cfrc[i] = d.cfrc_ext
        obs = task.obs(sim, slice(None))
        reward, term = task.reward_done(sim, before, actions)
        self.elapsed += 1
        trunc = (
            self.elapsed >= self.max_steps
            if self.max_steps is not None
            else np.zeros(self.num_envs, dtype=bool)
        )
        done = term | trunc
        final_obs = obs
        if done.any():
            final_obs = obs.copy()
            rows = np.flatnonzero(done)
            obs[rows] = self._reset_rows(rows)
        self._obs = obs
        return StepResult(obs, np.asarray(reward, dtype=np.float64), term, trunc & ~term, final_obs)

    # -- state -----------------------------------------------------------------------------
    def supports_state_restore(self) -> bool:
        return True

    def get_env_state(self, i: int) -> dict[str, Any]:
        return {
            "rng": self._rng(i).bit_generator.state,
            "elapsed": int(self.elapsed[i]),
            "mujoco": self.batch.state[i].copy(),
        }

    def set_env_state(self, i: int, state: dict[str, Any]) -> None:
        self._rng(i).bit_generator.state = state["rng"]
        if "elapsed" in state:
            self.elapsed[i] = state["elapsed"]
        self.batch.state[i] = state["mujoco"]
        self.batch.forward([i])  # as GymVecEnv's restore: mj_setState, mj_forward

    def get_state(self) -> dict[str, Any]:
        return {"envs": [self.get_env_state(i) for i in range(self.num_envs)]}

    def set_state(self, state: dict[str, Any]) -> None:
        envs = state["envs"]
        if len(envs) != self.num_envs:
            raise EnvError(f"state of {len(envs)} environments for a vector env of {self.num_envs}")
        for i, s in enumerate(envs):
            self.set_env_state(i, s)

    def close(self) -> None:
        self._ref.close()


def _why_not(env_id: str) -> str | None:
    if not _has_batch():
        return "the installed mujoco has no mujoco.batch (MuJoCo >= 3.17 has it)"
    if env_id in TASKS:
        return None
    return f"it reproduces only {', '.join(TASKS)}"


_told: set[str] = set()


def _is_mujoco(env_id: str) -> bool:
    """Whether ``env_id``'s class is a Gymnasium ``MujocoEnv`` (imports its module)."""
    try:
        from gymnasium.envs.mujoco import MujocoEnv
        from gymnasium.envs.registration import load_env_creator

        entry = gym.spec(env_id).entry_point
        cls = load_env_creator(entry) if isinstance(entry, str) else entry
    except Exception:  # not a registered id, or its module does not import
        return False
    return isinstance(cls, type) and issubclass(cls, MujocoEnv)


def _auto(env_id: str) -> bool:
    """``--vec-env auto`` picks the batch for the tasks it reproduces; for another MuJoCo task
    it says once that the Gymnasium backend runs it."""
    why = _why_not(env_id)
    if why is None:
        return True
    if env_id not in _told and _is_mujoco(env_id):
        _told.add(env_id)
        sys.stderr.write(f"optexp: {env_id} runs on --vec-env gymnasium (batch: {why})\n")
    return False


@register_backend("batch", supports=_why_not, auto=_auto, priority=50)
def make_batch(env_id: str, num_envs: int, opts: dict[str, Any]) -> VecEnv:
    """Gymnasium's MuJoCo v5 tasks on a threaded ``mujoco.batch.Batch``."""
    return MujocoBatchVecEnv(env_id=env_id, num_envs=num_envs, opts=dict(opts))
