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
from optexp.errors import EnvError

Rows = np.ndarray  # int64 indices of sub-environments


class _Sim:
    """Live ``(N, ...)`` views of the batch's fields that the tasks read."""

    def __init__(self, batch: Any, fields: tuple[str, ...], cfrc: bool) -> None:
        self.batch = batch
        self.qpos: np.ndarray = batch.bind("qpos")
        self.qvel: np.ndarray = batch.bind("qvel")
        self.ctrl: np.ndarray = batch.bind("ctrl")
        self.out: dict[str, np.ndarray] = {f: batch.bind(f) for f in fields}
        n = batch.nsim
        model = batch.model
        # cfrc_ext after mj_rnePostConstraint, [N, nbody, 6]; zero after a reset, as
        # mj_resetData leaves it (mj_forward does not compute it)
        self.cfrc = np.zeros((n, model.nbody, 6)) if cfrc else None


class _Task:
    """One Gymnasium v5 task: what its ``step``/``reset_model`` compute besides ``mj_step``.

    Each method reproduces the Gymnasium code named in its docstring, vectorized over rows.
    """

    fields: tuple[str, ...] = ()
    cfrc: bool = False

    def __init__(self, u: Any) -> None:
        self.u = u
        self.dt = float(u.dt)
        self.init_qpos = u.init_qpos.copy()
        self.init_qvel = u.init_qvel.copy()
        self.nq, self.nv = int(u.model.nq), int(u.model.nv)

    def sample_reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """``reset_model``'s draws: ``(qpos [nq], qvel [nv])``."""
        s = self.u._reset_noise_scale
        qpos = self.init_qpos + rng.uniform(low=-s, high=s, size=self.nq)
        qvel = self.init_qvel + rng.uniform(low=-s, high=s, size=self.nv)
        return qpos, qvel

    def before(self, sim: _Sim) -> Any:
        """What ``step`` reads before ``do_simulation``."""
        return None

    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        """``_get_obs`` for ``rows``: ``[n, obs_dim]``."""
        raise NotImplementedError

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """``step``'s reward ``[N]`` and ``terminated`` ``[N]`` after ``do_simulation``."""
        raise NotImplementedError


def _ctrl_cost(w: float, action: np.ndarray) -> np.ndarray:
    # control_cost: w * np.sum(np.square(action)), per row
    return w * np.sum(np.square(action), axis=1)


def _qpos_qvel_obs(sim: _Sim, rows: Rows | slice, skip: int, clip: bool) -> np.ndarray:
    pos = sim.qpos[rows, skip:]
    vel = sim.qvel[rows]
    if clip:
        vel = np.clip(vel, -10, 10)
    return np.concatenate((pos, vel), axis=1)


class _Planar(_Task):
    """Hopper, Walker2d, HalfCheetah, Swimmer: forward velocity of ``qpos[0]``."""

    clip_vel = False
    nskip = 1

    def __init__(self, u: Any) -> None:
        super().__init__(u)
        self.skip = self.nskip if u._exclude_current_positions_from_observation else 0

    def before(self, sim: _Sim) -> np.ndarray:
        return sim.qpos[:, 0].copy()

    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        return _qpos_qvel_obs(sim, rows, self.skip, self.clip_vel)

    def _forward(self, sim: _Sim, before: np.ndarray) -> np.ndarray:
        x_velocity = (sim.qpos[:, 0] - before) / self.dt
        return self.u._forward_reward_weight * x_velocity


class _Hopper(_Planar):
    clip_vel = True

    def healthy(self, sim: _Sim) -> np.ndarray:
        u = self.u
        z, angle = sim.qpos[:, 1], sim.qpos[:, 2]
        state = np.concatenate((sim.qpos, sim.qvel), axis=1)[:, 2:]  # state_vector()[2:]
        lo, hi = u._healthy_state_range
        zlo, zhi = u._healthy_z_range
        alo, ahi = u._healthy_angle_range
        ok_state = np.all(np.logical_and(lo < state, state < hi), axis=1)
        return ok_state & (zlo < z) & (z < zhi) & (alo < angle) & (angle < ahi)

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        u = self.u
        healthy = self.healthy(sim)
        rewards = self._forward(sim, before) + healthy * u._healthy_reward
        reward = rewards - _ctrl_cost(u._ctrl_cost_weight, action)
        return reward, ~healthy & u._terminate_when_unhealthy


class _Walker2d(_Hopper):
    def healthy(self, sim: _Sim) -> np.ndarray:
        u = self.u
        z, angle = sim.qpos[:, 1], sim.qpos[:, 2]
        zlo, zhi = u._healthy_z_range
        alo, ahi = u._healthy_angle_range
        return (zlo < z) & (z < zhi) & (alo < angle) & (angle < ahi)


class _HalfCheetah(_Planar):
    def sample_reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        s = self.u._reset_noise_scale
        qpos = self.init_qpos + rng.uniform(low=-s, high=s, size=self.nq)
        qvel = self.init_qvel + s * rng.standard_normal(self.nv)
        return qpos, qvel

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        reward = self._forward(sim, before) - _ctrl_cost(self.u._ctrl_cost_weight, action)
        return reward, np.zeros(len(reward), dtype=bool)


class _Swimmer(_HalfCheetah):
    nskip = 2
    sample_reset = _Task.sample_reset


class _Ant(_Task):
    fields = ("xpos",)
    cfrc = True

    def __init__(self, u: Any) -> None:
        super().__init__(u)
        mb = u._main_body
        self.body = int(mb) if not isinstance(mb, str) else int(u.model.body(mb).id)
        self.skip = 2 if u._exclude_current_positions_from_observation else 0

    sample_reset = _HalfCheetah.sample_reset

    def before(self, sim: _Sim) -> np.ndarray:
        return sim.out["xpos"][:, self.body, :2].copy()

    def contact_forces(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        assert sim.cfrc is not None
        lo, hi = self.u._contact_force_range
        return np.clip(sim.cfrc[rows], lo, hi)

    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        parts = [sim.qpos[rows, self.skip :], sim.qvel[rows]]
        if self.u._include_cfrc_ext_in_observation:
            cf = self.contact_forces(sim, rows)[:, 1:]
            parts.append(cf.reshape(cf.shape[0], -1))
        return np.concatenate(parts, axis=1)

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        u = self.u
        xy_velocity = (sim.out["xpos"][:, self.body, :2] - before) / self.dt
        forward = xy_velocity[:, 0] * u._forward_reward_weight
        state = np.concatenate((sim.qpos, sim.qvel), axis=1)
        zlo, zhi = u._healthy_z_range
        z = state[:, 2]
        healthy = np.isfinite(state).all(axis=1) & (zlo <= z) & (z <= zhi)
        rewards = forward + healthy * u._healthy_reward
        cf = self.contact_forces(sim, slice(None))
        contact = u._contact_cost_weight * np.sum(np.square(cf).reshape(len(cf), -1), axis=1)
        costs = _ctrl_cost(u._ctrl_cost_weight, action) + contact
        return rewards - costs, ~healthy & u._terminate_when_unhealthy


class _HumanoidBase(_Task):
    fields: tuple[str, ...] = ("cinert", "cvel", "qfrc_actuator")
    cfrc = True

    def __init__(self, u: Any) -> None:
        super().__init__(u)
        self.skip = 2 if u._exclude_current_positions_from_observation else 0

    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        u = self.u
        assert sim.cfrc is not None
        parts = [sim.qpos[rows, self.skip :], sim.qvel[rows]]
        n = parts[1].shape[0]
        if u._include_cinert_in_observation is True:
            parts.append(sim.out["cinert"][rows, 1:].reshape(n, -1))
        if u._include_cvel_in_observation is True:
            parts.append(sim.out["cvel"][rows, 1:].reshape(n, -1))
        if u._include_qfrc_actuator_in_observation is True:
            parts.append(sim.out["qfrc_actuator"][rows, 6:])
        if u._include_cfrc_ext_in_observation is True:
            parts.append(sim.cfrc[rows, 1:].reshape(n, -1))
        return np.concatenate(parts, axis=1)

    def _sq_sum(self, x: np.ndarray) -> np.ndarray:
        return np.sum(np.square(x).reshape(len(x), -1), axis=1)


class _Humanoid(_HumanoidBase):
    fields = ("cinert", "cvel", "qfrc_actuator", "xipos")

    def __init__(self, u: Any) -> None:
        super().__init__(u)
        self.mass = u.model.body_mass.copy()

    def _mass_center(self, sim: _Sim) -> np.ndarray:
        # mass_center(): einsum("b,bj->j", body_mass, xipos) / body_mass.sum(), per row
        xipos = sim.out["xipos"]
        denom = self.mass.sum()
        return np.stack([(np.einsum("b,bj->j", self.mass, x) / denom)[0:2] for x in xipos])

    def before(self, sim: _Sim) -> np.ndarray:
        return self._mass_center(sim)

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        u = self.u
        assert sim.cfrc is not None
        xy_velocity = (self._mass_center(sim) - before) / self.dt
        forward = u._forward_reward_weight * xy_velocity[:, 0]
        zlo, zhi = u._healthy_z_range
        z = sim.qpos[:, 2]
        healthy = (zlo < z) & (z < zhi)
        rewards = forward + healthy * u._healthy_reward
        ctrl = u._ctrl_cost_weight * self._sq_sum(sim.ctrl)  # Humanoid: data.ctrl
        lo, hi = u._contact_cost_range
        contact = np.clip(u._contact_cost_weight * self._sq_sum(sim.cfrc), lo, hi)
        return rewards - (ctrl + contact), ~healthy & u._terminate_when_unhealthy


class _HumanoidStandup(_HumanoidBase):
    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        u = self.u
        assert sim.cfrc is not None
        uph = (sim.qpos[:, 2] - 0) / u.model.opt.timestep
        ctrl = u._ctrl_cost_weight * self._sq_sum(sim.ctrl)
        lo, hi = u._impact_cost_range
        impact = np.clip(u._impact_cost_weight * self._sq_sum(sim.cfrc), lo, hi)
        return uph - ctrl - impact + 1, np.zeros(len(uph), dtype=bool)


class _InvertedPendulum(_Task):
    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        return np.concatenate((sim.qpos[rows], sim.qvel[rows]), axis=1)

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        o = self.obs(sim, slice(None))
        term = ~np.isfinite(o).all(axis=1) | (np.abs(o[:, 1]) > 0.2)
        return (~term).astype(np.float64), term


class _InvertedDoublePendulum(_Task):
    fields = ("site_xpos", "qfrc_constraint")

    def sample_reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        s = self.u._reset_noise_scale
        qpos = self.init_qpos + rng.uniform(low=-s, high=s, size=self.nq)
        qvel = self.init_qvel + rng.standard_normal(self.nv) * s
        return qpos, qvel

    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        # per row, as Gymnasium computes sin/cos on one row (SIMD paths may differ by length)
        idx = np.arange(sim.qpos.shape[0])[rows]
        qfrc = sim.out["qfrc_constraint"]
        return np.stack(
            [
                np.concatenate(
                    [
                        sim.qpos[i, :1],
                        np.sin(sim.qpos[i, 1:]),
                        np.cos(sim.qpos[i, 1:]),
                        np.clip(sim.qvel[i], -10, 10),
                        np.clip(qfrc[i], -10, 10)[:1],
                    ]
                )
                for i in idx
            ]
        )

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        site = sim.out["site_xpos"][:, 0]
        x, y = site[:, 0], site[:, 2]
        term = y <= 1
        v1, v2 = sim.qvel[:, 1], sim.qvel[:, 2]
        dist_penalty = 0.01 * x**2 + (y - 2) ** 2
        vel_penalty = 1e-3 * v1**2 + 5e-3 * v2**2
        alive = self.u._healthy_reward * (~term).astype(np.int64)
        return alive - dist_penalty - vel_penalty, term


class _Reacher(_Task):
    fields = ("xpos",)

    def __init__(self, u: Any) -> None:
        super().__init__(u)
        self.tip = int(u.model.body("fingertip").id)
        self.target = int(u.model.body("target").id)

    def sample_reset(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        qpos = rng.uniform(low=-0.1, high=0.1, size=self.nq) + self.init_qpos
        while True:
            goal = rng.uniform(low=-0.2, high=0.2, size=2)
            if np.linalg.norm(goal) < 0.2:
                break
        qpos[-2:] = goal
        qvel = self.init_qvel + rng.uniform(low=-0.005, high=0.005, size=self.nv)
        qvel[-2:] = 0
        return qpos, qvel

    def _vec(self, sim: _Sim, i: int) -> np.ndarray:
        x = sim.out["xpos"][i]
        return x[self.tip] - x[self.target]

    def obs(self, sim: _Sim, rows: Rows | slice) -> np.ndarray:
        idx = np.arange(sim.qpos.shape[0])[rows]
        out = []
        for i in idx:
            qpos = sim.qpos[i].flatten()
            theta = qpos[:2]
            out.append(
                np.concatenate(
                    [np.cos(theta), np.sin(theta), qpos[2:], sim.qvel[i, :2], self._vec(sim, i)[:2]]
                )
            )
        return np.stack(out)

    def reward_done(
        self, sim: _Sim, before: Any, action: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        u = self.u
        n = len(action)
        dist = np.array([-np.linalg.norm(self._vec(sim, i)) for i in range(n)])
        reward_dist = dist * u._reward_dist_weight
        reward_ctrl = -np.square(action).sum(axis=1) * u._reward_control_weight
        return reward_dist + reward_ctrl, np.zeros(n, dtype=bool)


# the Gymnasium class each task reproduces, by module and name (checked on the reference env)
TASKS: dict[str, tuple[str, type[_Task]]] = {
    "Hopper-v5": ("gymnasium.envs.mujoco.hopper_v5.HopperEnv", _Hopper),
    "Walker2d-v5": ("gymnasium.envs.mujoco.walker2d_v5.Walker2dEnv", _Walker2d),
    "Swimmer-v5": ("gymnasium.envs.mujoco.swimmer_v5.SwimmerEnv", _Swimmer),
    "HalfCheetah-v5": ("gymnasium.envs.mujoco.half_cheetah_v5.HalfCheetahEnv", _HalfCheetah),
    "Ant-v5": ("gymnasium.envs.mujoco.ant_v5.AntEnv", _Ant),
    "Humanoid-v5": ("gymnasium.envs.mujoco.humanoid_v5.HumanoidEnv", _Humanoid),
    "HumanoidStandup-v5": (
        "gymnasium.envs.mujoco.humanoidstandup_v5.HumanoidStandupEnv",
        _HumanoidStandup,
    ),
    "InvertedPendulum-v5": (
        "gymnasium.envs.mujoco.inverted_pendulum_v5.InvertedPendulumEnv",
        _InvertedPendulum,
    ),
    "InvertedDoublePendulum-v5": (
        "gymnasium.envs.mujoco.inverted_double_pendulum_v5.InvertedDoublePendulumEnv",
        _InvertedDoublePendulum,
    ),
    "Reacher-v5": ("gymnasium.envs.mujoco.reacher_v5.ReacherEnv", _Reacher),
}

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
