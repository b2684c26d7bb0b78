"""The one episode loop: step ``N`` environments until each one's episode has ended.

Population evaluation (one episode per candidate), policy evaluation, the policy-gradient
variance experiment's episodes and vine's branch rollouts all run "act, step, add the reward
where the episode is alive, mask out the episodes that ended" until none is alive (or a step
limit); :func:`run_episodes` is that loop. Continuing samplers (single path, vine's trunk), whose
episodes run on across iterations, step a fixed number of times instead and keep their own loop.

Every step's rewards and reached states pass the NaN/inf guard
(:func:`optexp.core.guards.check_step_finite`), so no rollout hands a non-finite figure on.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from optexp.core.guards import check_step_finite
from optexp.envs.base import StepResult, VecEnv


@dataclass(frozen=True, kw_only=True)
class Rollout:
    """What :func:`run_episodes` returns.

    Attributes:
        returns: ``[N]`` float64 Σ_t γ^t r_t over each sub-environment's episode (γ = 1:
            the undiscounted return); 0 where a sub-environment was inactive from the start.
        lengths: ``[N]`` int64 steps of each episode.
        steps: environment steps of the active episodes (Σ lengths).
        alive: ``[N]`` bool, the episodes still running when ``max_steps`` stopped the loop.
        terminated: ``[N]`` bool, the episodes that ended by termination (a fall, a terminal
            state), not by the time limit.
        obs: ``[N, ...]`` the observations after the last step (reset ones where an episode
            ended).
    """

    returns: np.ndarray
    lengths: np.ndarray
    steps: int
    alive: np.ndarray
    obs: np.ndarray
    terminated: np.ndarray


def run_episodes(
    env: VecEnv,
    obs: np.ndarray,
    act: Callable[[int, np.ndarray], np.ndarray],
    *,
    active: np.ndarray | None = None,
    max_steps: int | None = None,
    gamma: float = 1.0,
    score: bool = False,
    on_step: Callable[[int, np.ndarray, StepResult, np.ndarray], None] | None = None,
) -> Rollout:
    """Run ``env`` from ``obs [N, ...]`` until every active sub-environment's episode has ended.

    Args:
        env: the vector environment (same-step autoreset: an ended copy goes on from a reset
            state, masked out).
        obs: ``[N, ...]`` the observations to act on first.
        act: ``(t, obs [N, ...]) -> actions [N, ...]`` for step ``t`` (0, 1, ...), for every
            sub-environment (masked ones included, so batched policies keep their shapes).
        active: ``[N]`` bool, the sub-environments whose episodes count (default: all).
        max_steps: stop after this many steps even if episodes are alive (see
            :attr:`Rollout.alive`).
        gamma: discount of :attr:`Rollout.returns` (Q̂ of vine's branches, sec. 3.5.2).
        score: sum the game's score (:attr:`~optexp.envs.base.StepResult.score`: Atari's
            unclipped reward) instead of the training reward, for returns that are reported
            or ranked (evaluation, population fitness) rather than learned from.
        on_step: called after each step as ``on_step(t, obs_acted_on, result, alive)`` with
            ``alive [N]`` the episodes alive *during* the step (do not keep it: copy it).

    Raises:
        NonFiniteError: a summed reward (or score) or a reached state is NaN or infinite
            (naming the step and the sub-environment).
    """
    n = env.num_envs
    alive = np.ones(n, dtype=bool) if active is None else np.array(active, dtype=bool)
    if alive.shape != (n,):
        raise ValueError(f"active must have shape ({n},), got {alive.shape}")
    ret = np.zeros(n)
    length = np.zeros(n, dtype=np.int64)
    terminated = np.zeros(n, dtype=bool)
    steps = 0
    disc = 1.0
    t = 0
    while alive.any() and (max_steps is None or t < max_steps):
        res = env.step(act(t, obs))
        r = res.score if score else res.rewards
        check_step_finite(t, r, res.final_obs)
        if on_step is not None:
            on_step(t, obs, res, alive)
        ret += disc * r * alive
        steps += int(alive.sum())
        length += alive
        terminated |= alive & res.terminated
        alive &= ~(res.terminated | res.truncated)
        disc *= gamma
        obs = res.obs
        t += 1
    return Rollout(
        returns=ret, lengths=length, steps=steps, alive=alive, obs=obs, terminated=terminated
    )
