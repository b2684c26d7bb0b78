"""The thesis's locomotion tasks (sec. 3.8.1, 4.6.2) as subclasses of Gymnasium's MuJoCo v5 envs.

Each class keeps its v5 parent's model, simulation (``do_simulation``), observation code and reset
and replaces ``step`` (reward and termination). It also sets the observation to the full state
(a parent keyword) and, where the thesis asks for it, the physics timestep and the reset
distribution. Registered by
:func:`optexp.envs.locomotion.register_thesis_envs`; this module imports ``mujoco``.

Quantities (the same in every class):

* u, the effort in ‖u‖²: the actuators' input, the policy's action clamped to its control range
  (``effort_units="control"``, the default, rllab's and Gymnasium's units), or the joint torques
  in N·m, gear × ``data.actuator_force`` (``effort_units="torque"``).
* v_fwd, the forward velocity: (x_after − x_before) / dt over one control step, x the root's
  ``qpos[0]`` for the 2D robots and the x of the whole-body centre of mass for the 3D ones.
* f_impact: the ground's contact forces on the robot, from MuJoCo's contact data
  (``mj_contactForce`` per contact, rotated to the world frame and summed per body);
  ‖f_impact‖² = Σ_bodies ‖F_b‖², each component first clipped to ±``impact_clip`` N (1 N by
  default, rllab's convention). Contacts of the robot with itself are not
  impacts and are left out.
* the observation is the full state, all generalized positions (the root's x, and y in 3D,
  included) and velocities: sec. 3.8.1 says "the states of the robots are their generalized
  positions and velocities", and its dimensions match only with the root position in (swimmer 10,
  hopper 12, walker 18, quadruped 29). Pass ``exclude_current_positions_from_observation=True``
  for v5's convention.
* the centre of mass and the head height: from ``data.xipos``/``data.geom_xpos`` recomputed
  (``mj_kinematics``) at the state reached, so they are exact functions of ``qpos`` (Gymnasium v5
  reads them one physics substep stale). The contact forces are those MuJoCo solved in the last
  physics substep of the step.
"""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
from gymnasium.envs.mujoco.ant_v5 import AntEnv
from gymnasium.envs.mujoco.hopper_v5 import HopperEnv
from gymnasium.envs.mujoco.humanoid_v5 import HumanoidEnv
from gymnasium.envs.mujoco.humanoidstandup_v5 import HumanoidStandupEnv
from gymnasium.envs.mujoco.swimmer_v5 import SwimmerEnv
from gymnasium.envs.mujoco.walker2d_v5 import Walker2dEnv

Info = dict[str, float]


def joint_torques(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """u: the joint torques ``[nu]`` in N·m applied during the last step.

    For a joint transmission the torque on the joint is gear × the actuator's scalar force
    (``actuator_force``, the control clamped to its range for these motors).
    """
    if np.any(model.actuator_trntype != mujoco.mjtTrn.mjTRN_JOINT):
        raise ValueError(
            f"actuator transmission types {sorted(set(model.actuator_trntype.tolist()))}: "
            "joint torques are defined here only for joint transmissions (mjTRN_JOINT = 0)"
        )
    return model.actuator_gear[:, 0] * data.actuator_force


EFFORT_UNITS = ("control", "torque")


def effort(model: mujoco.MjModel, data: mujoco.MjData, units: str) -> np.ndarray:
    """u of the thesis's quadratic effort penalty ‖u‖², ``[nu]``.

    ``control`` (the default): the actuators' input, the policy's action clamped to the control
    range (``actuator_force`` of these unit-gain motors) — the units in which rllab, the
    thesis's code base, and Gymnasium charge control cost. ``torque``: gear × that, the joint
    torque in N·m. With the v5 gears (150-200 on the 2D robots) the torque reading makes the
    1e-5 penalty of sec. 3.8.1 about 4e4 times larger and dominant: a random swimmer pays ≈ 0.15
    per step against a forward reward of at most ≈ 0.3 (docs/tasks.md).
    """
    if units == "control":
        return np.array(data.actuator_force, copy=True)
    if units == "torque":
        return joint_torques(model, data)
    raise ValueError(f"effort units {units!r} unknown: use control or torque")


def center_of_mass(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The whole-body centre of mass ``[3]`` (mass-weighted mean of the bodies' ``xipos``)."""
    return np.einsum("b,bj->j", model.body_mass, data.xipos) / model.body_mass.sum()


def ground_contact_forces(model: mujoco.MjModel, data: mujoco.MjData) -> np.ndarray:
    """The world's contact force on each body, ``[nbody, 3]`` in N, world frame.

    Sums ``mj_contactForce`` (the force of geom1 on geom2, in the contact frame) over the active
    contacts that involve a geom of the world body (0); robot-robot contacts are left out.
    """
    out = np.zeros((model.nbody, 3))
    f6 = np.zeros(6)
    for i in range(data.ncon):
        c = data.contact[i]
        b1, b2 = int(model.geom_bodyid[c.geom1]), int(model.geom_bodyid[c.geom2])
        if (b1 == 0) == (b2 == 0):  # robot with itself, or world with world
            continue
        mujoco.mj_contactForce(model, data, i, f6)
        f_world = c.frame.reshape(3, 3).T @ f6[:3]  # rows of ``frame`` are the contact axes
        if b1 == 0:
            out[b2] += f_world
        else:
            out[b1] -= f_world
    return out


def impact_penalty(
    forces: np.ndarray, weight: float, clip: float | None, excess_over: float | None = None
) -> float:
    """−weight · ‖f_impact‖² (sec. 4.6.2), each force component first clipped to ±``clip`` N.

    forces: [bodies, 3] ground contact forces (N). ``clip=None`` squares the forces as they are.
    The clip is rllab's (the thesis's code base: ``np.clip(cfrc_ext, -1, 1)`` in its humanoid and
    ant), and it is what makes the thesis's constant offsets reward long episodes on the v5 robots:
    unclipped, the static support force alone costs a standing v5 humanoid about 0.85 a step
    against its +0.2 (docs/tasks.md). ``excess_over`` (N; ``impact_form="excess"``) replaces the
    clip: −weight · Σ_b max(‖F_b‖ − excess_over, 0)², only the part of each body's force above
    the robot's weight, so standing costs nothing and a hard landing costs its excess squared.
    """
    if excess_over is not None:
        over = np.maximum(np.linalg.norm(forces, axis=-1) - excess_over, 0.0)
        return -weight * float(np.sum(over * over))
    f = forces if clip is None else np.clip(forces, -clip, clip)
    return -weight * float(np.sum(f * f))


IMPACT_FORMS = ("clip", "excess")


def _excess_over(model: Any, form: str, clip: float | None) -> float | None:
    """The threshold of ``impact_form`` (None: the clipped or raw form): the robot's weight."""
    if form not in IMPACT_FORMS:
        raise ValueError(f"impact_form must be one of {', '.join(IMPACT_FORMS)}, got {form!r}")
    if form == "clip":
        return None
    if clip != 1.0:
        raise ValueError(
            f"impact_form='excess' does not clip: leave impact_clip at 1.0, got {clip!r}"
        )
    return float(model.body_mass.sum()) * float(-model.opt.gravity[2])  # W = m g, N


def _check_clip(clip: float | None) -> float | None:
    if clip is not None and not (np.isfinite(clip) and clip > 0):
        raise ValueError(f"impact_clip must be a positive number of newtons or None, got {clip!r}")
    return clip


class _ThesisStep:
    """The shared ``step``: simulate, then the subclass's reward terms and termination.

    Subclasses define ``_forward_position``, ``_reward_terms`` and ``_terminated``; the reward is
    the sum of the terms, each reported in ``info`` under its key.
    """

    def _init_impact(self, weight: float, clip: float | None, form: str) -> None:
        """The contact term's weight, clip and form (``impact_form``), once the model exists."""
        self.impact_cost_weight = weight
        self.impact_clip = _check_clip(clip)
        self.impact_form = form
        self._impact_excess = _excess_over(self.model, form, clip)

    def _impact(self, forces: np.ndarray) -> float:
        """The contact term of ``forces [bodies, 3]`` (N): −w‖f_impact‖² (sec. 4.6.2's table)."""
        return impact_penalty(
            forces, self.impact_cost_weight, self.impact_clip, self._impact_excess
        )

    model: mujoco.MjModel
    data: mujoco.MjData
    frame_skip: int
    dt: float
    render_mode: str | None

    effort_units: str = "control"

    # do_simulation, _get_obs and render come from MujocoEnv and the v5 parent

    def _effort(self) -> np.ndarray:
        return effort(self.model, self.data, self.effort_units)

    def _forward_position(self) -> float:
        return float(self.data.qpos[0])

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        raise NotImplementedError

    def _terminated(self) -> bool:
        return False

    # MujocoEnv annotates step's reward as np.float64 and its info as dict[str, np.float64],
    # narrower than gym.Env's (SupportsFloat, dict[str, Any]) that its own v5 tasks return: hence
    # the `type: ignore[misc]` on each Thesis* class that combines this step with a MujocoEnv.
    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        x_before = self._forward_position()
        self.do_simulation(action, self.frame_skip)  # type: ignore[attr-defined]
        # mj_step leaves xpos/xipos one substep behind qpos; recompute them from the new qpos so
        # that every reward term is a function of the state reached (and of the integration state
        # alone, which is what a save/restore with mjSTATE_INTEGRATION + mj_forward reproduces).
        mujoco.mj_kinematics(self.model, self.data)
        v_fwd = (self._forward_position() - x_before) / self.dt
        terminated = self._terminated()
        terms = self._reward_terms(v_fwd, terminated)
        reward = float(sum(terms.values()))
        info: dict[str, Any] = {"x_velocity": v_fwd, **terms}
        if self.render_mode == "human":
            self.render()  # type: ignore[attr-defined]
        obs = self._get_obs()  # type: ignore[attr-defined]
        return obs, reward, terminated, False, info


class ThesisSwimmer(_ThesisStep, SwimmerEnv):  # type: ignore[misc]
    """Swimmer, sec. 3.8.1: r = v_x − 1e-5‖u‖².

    Swimmer-v5's model, timestep (0.01 s × 4 = 0.04 s) and reset (uniform ±0.1 around the reference
    configuration); observation the full state (10 numbers); never terminates; 1000 steps
    (Table 2's path length).
    """

    def __init__(
        self, *, effort_units: str = "control", ctrl_cost_weight: float = 1e-5, **kwargs: Any
    ) -> None:
        kwargs.setdefault("exclude_current_positions_from_observation", False)  # full state
        if effort_units not in EFFORT_UNITS:
            raise ValueError(f"effort_units must be control or torque, got {effort_units!r}")
        self.effort_units = effort_units
        super().__init__(**kwargs)
        self.thesis_ctrl_cost_weight = ctrl_cost_weight

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        u = self._effort()
        # sec. 3.8.1: r(x, u) = v_x − 1e-5‖u‖²
        ctrl = -self.thesis_ctrl_cost_weight * float(u @ u)
        return {"reward_forward": v_fwd, "reward_ctrl": ctrl}


class ThesisHopper(_ThesisStep, HopperEnv):  # type: ignore[misc]
    """Hopper, sec. 3.8.1: r = v_x − 1e-5‖u‖² + 1 if the state reached is not terminal.

    Ends when the hopper falls: torso height ``qpos[1] ≤ 0.7`` or torso angle ``|qpos[2]| ≥ 0.2``
    (Hopper-v5's thresholds; the thesis names height and angle but no values). Hopper-v5's third
    test (every state entry within ±100) is not applied: the thesis names only height and angle.
    The bonus follows v5: it is 0 on the step that reaches a terminal state. Hopper-v5's model,
    timestep (0.008 s) and reset; observation the full state (12 numbers; v5 clips the velocities
    to ±10); 1000 steps.
    """

    def __init__(
        self,
        *,
        effort_units: str = "control",
        ctrl_cost_weight: float = 1e-5,
        alive_bonus: float = 1.0,
        min_height: float = 0.7,
        max_abs_angle: float = 0.2,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("exclude_current_positions_from_observation", False)  # full state
        if effort_units not in EFFORT_UNITS:
            raise ValueError(f"effort_units must be control or torque, got {effort_units!r}")
        self.effort_units = effort_units
        super().__init__(**kwargs)
        self.thesis_ctrl_cost_weight = ctrl_cost_weight
        self.alive_bonus = alive_bonus
        self.min_height = min_height
        self.max_abs_angle = max_abs_angle

    def _terminated(self) -> bool:
        z, angle = float(self.data.qpos[1]), float(self.data.qpos[2])
        # "not (healthy)" so that a NaN state ends the episode
        return not (z > self.min_height and abs(angle) < self.max_abs_angle)

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        u = self._effort()
        return {  # sec. 3.8.1: the swimmer's reward plus +1 in a non-terminal state
            "reward_forward": v_fwd,
            "reward_ctrl": -self.thesis_ctrl_cost_weight * float(u @ u),
            "reward_alive": 0.0 if terminated else self.alive_bonus,
        }


class ThesisWalker2d(_ThesisStep, Walker2dEnv):  # type: ignore[misc]
    """Walker, sec. 3.8.1: the hopper's reward minus a penalty for strong foot impacts.

    r = v_x − 1e-5‖u‖² + 1[s' not terminal] − 1e-5 Σ_feet ‖F_foot‖², F_foot the ground's
    contact force on the foot body (N), each component clipped to ±1 N (``impact_clip``, as the
    3D tasks; ``None`` for the raw forces, under which a random policy pays about 1.9 a step and
    is paid to fall). The thesis gives neither the impact term's form nor its weight: the
    quadratic form and the weight 1e-5 are its 3D biped's (sec. 4.6.2), and the base reward is
    the hopper's (Figure 4's note: standing still scores 1 per step for the hopper and the
    walker). Ends as Walker2d-v5: torso height outside (0.8, 2.0) or angle outside (−1, 1).
    Walker2d-v5's model (``walker2d_v5.xml``), timestep (0.008 s) and reset; observation the full
    state (18 numbers, velocities clipped to ±10 as in v5); 1000 steps.
    """

    FEET = ("foot", "foot_left")

    def __init__(
        self,
        *,
        effort_units: str = "control",
        ctrl_cost_weight: float = 1e-5,
        impact_cost_weight: float = 1e-5,
        impact_clip: float | None = 1.0,
        impact_form: str = "clip",
        alive_bonus: float = 1.0,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("exclude_current_positions_from_observation", False)  # full state
        if effort_units not in EFFORT_UNITS:
            raise ValueError(f"effort_units must be control or torque, got {effort_units!r}")
        self.effort_units = effort_units
        super().__init__(**kwargs)
        self.thesis_ctrl_cost_weight = ctrl_cost_weight
        self._init_impact(impact_cost_weight, impact_clip, impact_form)
        self.alive_bonus = alive_bonus
        self._feet = np.array([self.model.body(name).id for name in self.FEET])

    def _terminated(self) -> bool:
        z, angle = float(self.data.qpos[1]), float(self.data.qpos[2])
        return not (0.8 < z < 2.0 and -1.0 < angle < 1.0)

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        u = self._effort()
        f = ground_contact_forces(self.model, self.data)[self._feet]
        return {
            "reward_forward": v_fwd,
            "reward_ctrl": -self.thesis_ctrl_cost_weight * float(u @ u),
            "reward_alive": 0.0 if terminated else self.alive_bonus,
            "reward_impact": self._impact(f),
        }


class _Thesis3D(_ThesisStep):
    """Sec. 4.6.2's common setup: 0.01 s control step, observation = (qpos, qvel)."""

    SIM_TIMESTEP: float  # physics step; × frame_skip = 0.01 s

    def _initialize_simulation(self) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model, data = super()._initialize_simulation()  # type: ignore[misc]
        model.opt.timestep = self.SIM_TIMESTEP
        return model, data

    def _forward_position(self) -> float:
        return float(center_of_mass(self.model, self.data)[0])


class ThesisHumanoid(_Thesis3D, HumanoidEnv):  # type: ignore[misc]
    """3D biped locomotion, sec. 4.6.2: r = v_fwd − 1e-5‖u‖² − 1e-5‖f_impact‖² + 0.2.

    Ends when the centre of mass falls below 0.8 m (no upper bound). Humanoid-v5's model (17
    actuators, not the thesis's 10) at a 0.005 s physics step × 2 = 0.01 s; observation qpos and
    qvel (47 numbers: the state, as in the thesis; v5's cinert/cvel/qfrc_actuator/cfrc_ext terms
    are off); reset uniform ±0.01 around the reference configuration (v5's); 2000 steps. The
    +0.2 is a constant on every step. Each contact-force component is clipped to ±1 N before
    squaring (``impact_clip``, rllab's convention; ``None`` for the raw forces).
    """

    SIM_TIMESTEP = 0.005

    def __init__(
        self,
        *,
        effort_units: str = "control",
        ctrl_cost_weight: float = 1e-5,
        impact_cost_weight: float = 1e-5,
        impact_clip: float | None = 1.0,
        impact_form: str = "clip",
        alive_bonus: float = 0.2,
        min_com_height: float = 0.8,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("frame_skip", 2)
        for key in ("cinert", "cvel", "qfrc_actuator", "cfrc_ext"):
            kwargs.setdefault(f"include_{key}_in_observation", False)
        kwargs.setdefault("exclude_current_positions_from_observation", False)  # full state
        if effort_units not in EFFORT_UNITS:
            raise ValueError(f"effort_units must be control or torque, got {effort_units!r}")
        self.effort_units = effort_units
        super().__init__(**kwargs)
        self.thesis_ctrl_cost_weight = ctrl_cost_weight
        self._init_impact(impact_cost_weight, impact_clip, impact_form)
        self.alive_bonus = alive_bonus
        self.min_com_height = min_com_height

    def _terminated(self) -> bool:
        # sec. 4.6.2: the episode ends if the centre of mass falls below 0.8 m
        return not (center_of_mass(self.model, self.data)[2] >= self.min_com_height)

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        u = self._effort()
        f = ground_contact_forces(self.model, self.data)
        return {  # sec. 4.6.2 table, 3D biped locomotion
            "reward_forward": v_fwd,
            "reward_ctrl": -self.thesis_ctrl_cost_weight * float(u @ u),
            "reward_impact": self._impact(f),
            "reward_alive": self.alive_bonus,
        }


class ThesisAnt(_Thesis3D, AntEnv):  # type: ignore[misc]
    """Quadruped locomotion, sec. 4.6.2: r = v_fwd − 1e-6‖u‖² − 1e-3‖f_impact‖² + 0.05.

    Ends when the centre of mass falls below 0.2 m (no upper bound; v5 tests the torso's height
    against (0.2, 1.0)). Ant-v5's model (``ant.xml``, 0.01 s physics step) with one physics step per
    control step (0.01 s); observation qpos and qvel (29 numbers, as the thesis's; no cfrc_ext);
    reset uniform ±0.1 around the reference configuration for both qpos and qvel (v5 draws qvel
    from a normal); 2000 steps. v_fwd is the centre of mass's x velocity (v5 uses the torso's).
    Each contact-force component is clipped to ±1 N before squaring (``impact_clip``, rllab's
    convention; ``None`` for the raw forces).
    """

    SIM_TIMESTEP = 0.01

    def __init__(
        self,
        *,
        effort_units: str = "control",
        ctrl_cost_weight: float = 1e-6,
        impact_cost_weight: float = 1e-3,
        impact_clip: float | None = 1.0,
        impact_form: str = "clip",
        alive_bonus: float = 0.05,
        min_com_height: float = 0.2,
        **kwargs: Any,
    ) -> None:
        kwargs.setdefault("frame_skip", 1)
        kwargs.setdefault("include_cfrc_ext_in_observation", False)
        kwargs.setdefault("exclude_current_positions_from_observation", False)  # full state
        if effort_units not in EFFORT_UNITS:
            raise ValueError(f"effort_units must be control or torque, got {effort_units!r}")
        self.effort_units = effort_units
        super().__init__(**kwargs)
        self.thesis_ctrl_cost_weight = ctrl_cost_weight
        self._init_impact(impact_cost_weight, impact_clip, impact_form)
        self.alive_bonus = alive_bonus
        self.min_com_height = min_com_height

    def reset_model(self) -> np.ndarray:
        s = self._reset_noise_scale
        # sec. 4.6.2: initial state uniform around the reference configuration
        qpos = self.init_qpos + self.np_random.uniform(-s, s, size=self.model.nq)
        qvel = self.init_qvel + self.np_random.uniform(-s, s, size=self.model.nv)
        self.set_state(qpos, qvel)
        return self._get_obs()

    def _terminated(self) -> bool:
        return not (center_of_mass(self.model, self.data)[2] >= self.min_com_height)

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        u = self._effort()
        f = ground_contact_forces(self.model, self.data)
        return {  # sec. 4.6.2 table, quadruped locomotion
            "reward_forward": v_fwd,
            "reward_ctrl": -self.thesis_ctrl_cost_weight * float(u @ u),
            "reward_impact": self._impact(f),
            "reward_alive": self.alive_bonus,
        }


class ThesisHumanoidStandup(_Thesis3D, HumanoidStandupEnv):  # type: ignore[misc]
    """Biped getting up, sec. 4.6.2: r = −(h_head − 1.5)² − 1e-5‖u‖².

    h_head is the height (m) of the centre of the ``head`` geom. Starts on its back
    (HumanoidStandup-v5's reference configuration lies supine), uniform ±0.01 around it (v5's);
    never terminates; 2000 steps. HumanoidStandup-v5's model at a 0.005 s physics step × 2 =
    0.01 s; observation qpos and qvel (47 numbers).
    """

    SIM_TIMESTEP = 0.005

    def __init__(
        self,
        *,
        effort_units: str = "control",
        ctrl_cost_weight: float = 1e-5,
        target_height: float = 1.5,
        **kw: Any,
    ):
        kw.setdefault("frame_skip", 2)
        for key in ("cinert", "cvel", "qfrc_actuator", "cfrc_ext"):
            kw.setdefault(f"include_{key}_in_observation", False)
        kw.setdefault("exclude_current_positions_from_observation", False)  # full state
        if effort_units not in EFFORT_UNITS:
            raise ValueError(f"effort_units must be control or torque, got {effort_units!r}")
        self.effort_units = effort_units
        super().__init__(**kw)
        self.thesis_ctrl_cost_weight = ctrl_cost_weight
        self.target_height = target_height
        self._head = self.model.geom("head").id

    def _reward_terms(self, v_fwd: float, terminated: bool) -> Info:
        u = self._effort()
        h = float(self.data.geom_xpos[self._head, 2])
        return {  # sec. 4.6.2 table, biped getting up
            "reward_height": -((h - self.target_height) ** 2),
            "reward_ctrl": -self.thesis_ctrl_cost_weight * float(u @ u),
        }
