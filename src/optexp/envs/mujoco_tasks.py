"""Gymnasium's MuJoCo v5 tasks as vectorized numpy: what each task does besides ``mj_step``
(observation, reward, termination, reset noise), operation for operation, over ``N`` simulations
(``_Sim``). The vector env that steps them is :mod:`optexp.envs.mujoco_batch`."""

from __future__ import annotations

from typing import Any

import numpy as np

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
