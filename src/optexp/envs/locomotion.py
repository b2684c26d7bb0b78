"""The thesis's locomotion tasks as Gymnasium ids (sec. 3.8.1 and sec. 4.6.2), registered lazily.

``register_thesis_envs()`` (called on ``import optexp.envs``) registers each id by entry-point
string, so importing needs neither ``mujoco`` nor the Gymnasium MuJoCo modules; the environment
classes live in :mod:`optexp.envs.locomotion_envs` and are imported by ``gymnasium.make``.

=========================  ======================================================  =========
id                         reward (per control step)                               max steps
=========================  ======================================================  =========
ThesisSwimmer-v0           v_x − 1e-5‖u‖²                                          1000
ThesisHopper-v0            v_x − 1e-5‖u‖² + 1[s' not terminal]                     1000
ThesisWalker2d-v0          v_x − 1e-5‖u‖² + 1[s' not terminal] − 1e-5‖f_feet‖²     1000
ThesisHumanoid-v0          v_fwd − 1e-5‖u‖² − 1e-5‖f_impact‖² + 0.2                2000
ThesisAnt-v0               v_fwd − 1e-6‖u‖² − 1e-3‖f_impact‖² + 0.05               2000
ThesisHumanoidStandup-v0   −(h_head − 1.5)² − 1e-5‖u‖²                             2000
=========================  ======================================================  =========

u is the actuators' input, the action clamped to its control range (``effort_units="torque"``:
the joint torques, gear × that), f the ground's contact forces in N on each robot body, each
component clipped to ±1 N (``impact_clip``); every choice where the thesis is silent is listed in
docs/tasks.md and in each class's docstring.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym


@dataclass(frozen=True, kw_only=True)
class ThesisTask:
    """One registered task.

    Attributes:
        env_id: the Gymnasium id.
        class_name: the class in :mod:`optexp.envs.locomotion_envs`.
        max_episode_steps: the time limit (Table 2's path length 1000; sec. 4.6.2's 2000).
        base_id: the Gymnasium v5 task whose model it uses.
    """

    env_id: str
    class_name: str
    max_episode_steps: int
    base_id: str


THESIS_TASKS: tuple[ThesisTask, ...] = (
    ThesisTask(
        env_id="ThesisSwimmer-v0",
        class_name="ThesisSwimmer",
        max_episode_steps=1000,
        base_id="Swimmer-v5",
    ),
    ThesisTask(
        env_id="ThesisHopper-v0",
        class_name="ThesisHopper",
        max_episode_steps=1000,
        base_id="Hopper-v5",
    ),
    ThesisTask(
        env_id="ThesisWalker2d-v0",
        class_name="ThesisWalker2d",
        max_episode_steps=1000,
        base_id="Walker2d-v5",
    ),
    ThesisTask(
        env_id="ThesisHumanoid-v0",
        class_name="ThesisHumanoid",
        max_episode_steps=2000,
        base_id="Humanoid-v5",
    ),
    ThesisTask(
        env_id="ThesisAnt-v0", class_name="ThesisAnt", max_episode_steps=2000, base_id="Ant-v5"
    ),
    ThesisTask(
        env_id="ThesisHumanoidStandup-v0",
        class_name="ThesisHumanoidStandup",
        max_episode_steps=2000,
        base_id="HumanoidStandup-v5",
    ),
)

THESIS_ENV_IDS: tuple[str, ...] = tuple(t.env_id for t in THESIS_TASKS)


def register_thesis_envs() -> None:
    """Register every id of :data:`THESIS_TASKS` with Gymnasium (idempotent; imports no MuJoCo)."""
    for task in THESIS_TASKS:
        if task.env_id in gym.registry:
            continue
        gym.register(
            id=task.env_id,
            entry_point=f"optexp.envs.locomotion_envs:{task.class_name}",
            max_episode_steps=task.max_episode_steps,
        )
