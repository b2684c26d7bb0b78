"""The one episode loop (optexp.sampling.rollout.run_episodes) and the NaN/inf guard at every
sampler's boundary (issue 18, item 5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

import optexp
from optexp.envs.base import StepResult
from optexp.envs.cartpole import ContinuousCartPole
from optexp.errors import NonFiniteError
from optexp.sampling.rollout import run_episodes

SMALL = {"num_envs": 2, "progress": False}


class Countdown:
    """``N`` copies; copy ``i``'s episodes last ``lengths[i]`` steps and pay ``t + 1`` at their
    step ``t``; the last step is terminal (``truncated`` instead where ``truncate[i]``)."""

    def __init__(self, lengths, truncate=None, bad=None):
        self.lengths = np.asarray(lengths)
        self.num_envs = len(lengths)
        self.truncate = np.zeros(self.num_envs, bool) if truncate is None else np.asarray(truncate)
        self.t = np.zeros(self.num_envs, np.int64)
        self.bad = bad  # (step, env, "reward" | "obs")
        self.steps = 0
        self.seen_actions = []

    def reset(self, seed=None):
        self.t[:] = 0
        return self.t[:, None].astype(np.float32)

    def step(self, actions):
        self.seen_actions.append(np.array(actions))
        rewards = (self.t + 1).astype(np.float64)
        self.t += 1
        final = self.t[:, None].astype(np.float32)
        if self.bad is not None and self.bad[0] == self.steps:
            if self.bad[2] == "reward":
                rewards[self.bad[1]] = math.nan
            else:
                final[self.bad[1]] = math.inf
        self.steps += 1
        end = self.t >= self.lengths
        self.t[end] = 0
        return StepResult(
            obs=self.t[:, None].astype(np.float32),
            rewards=rewards,
            terminated=end & ~self.truncate,
            truncated=end & self.truncate,
            final_obs=final,
        )


def _brute(length: int, gamma: float) -> float:
    return sum(gamma**t * (t + 1) for t in range(length))


@pytest.mark.parametrize("gamma", [1.0, 0.9])
def test_returns_lengths_and_steps_by_enumeration(gamma):
    env = Countdown([3, 1, 5, 2], truncate=[False, True, False, True])
    calls = []

    def act(t, obs):
        calls.append((t, obs[:, 0].tolist()))
        return np.full(4, float(t))

    out = run_episodes(env, env.reset(), act, gamma=gamma)
    assert out.lengths.tolist() == [3, 1, 5, 2]
    assert out.steps == 11
    assert not out.alive.any()
    np.testing.assert_allclose(out.returns, [_brute(n, gamma) for n in (3, 1, 5, 2)], rtol=1e-15)
    # every copy is acted for at every step (masked ones too), with that step's observations
    assert [t for t, _ in calls] == [0, 1, 2, 3, 4]
    assert calls[1][1] == [1.0, 0.0, 1.0, 1.0]  # copy 1 was reset after its one-step episode
    # the ends by termination, not the truncated ones (evaluate()'s "falls"); the copy reset
    # after its truncated one-step episode terminates later, unseen
    assert out.terminated.tolist() == [True, False, True, False]


def test_inactive_copies_and_a_step_limit():
    env = Countdown([4, 2, 6])
    rec = []
    out = run_episodes(
        env,
        env.reset(),
        lambda t, o: np.zeros(3),
        active=np.array([True, False, True]),
        max_steps=3,
        on_step=lambda t, o, res, alive: rec.append(alive.copy()),
    )
    assert out.lengths.tolist() == [3, 0, 3] and out.steps == 6
    assert out.returns.tolist() == [6.0, 0.0, 6.0]
    assert out.alive.tolist() == [True, False, True]  # stopped by max_steps, not by the ends
    assert not out.terminated.any()  # copy 1's terminal step came while it was inactive
    assert [a.tolist() for a in rec] == [[True, False, True]] * 3
    with pytest.raises(ValueError, match=r"active must have shape \(3,\)"):
        run_episodes(env, env.reset(), lambda t, o: np.zeros(3), active=np.ones(2, bool))


@pytest.mark.parametrize("what", ["reward", "obs"])
def test_a_non_finite_step_is_refused_naming_step_and_copy(what):
    env = Countdown([9, 9, 9], bad=(2, 1, what))
    name = "reward" if what == "reward" else "observation"
    with pytest.raises(NonFiniteError, match=f"non-finite {name} at step 2 in sub-environment 1$"):
        run_episodes(env, env.reset(), lambda t, o: np.zeros(3))


BAD = {"env": "optexp_test_envs:make_bad_second", "env_kwargs": {"bad_step": 3}}


@pytest.mark.parametrize("algo", ["cem", "cma"])
def test_population_evaluation_stops_at_a_non_finite_reward(algo, tmp_path):
    """Population evaluation passes the same guard as single path: a NaN reward stops the run
    with one line before any update uses it."""
    with pytest.raises(NonFiniteError, match=r"iteration 0 .*non-finite reward at step \d+ in sub"):
        optexp.train(out=str(tmp_path / "r"), algo=algo, population=4, iters=2, **BAD, **SMALL)


class BadCartPole(ContinuousCartPole):
    """The embedded cart-pole, restorable, whose copy 1 pays NaN at its ``bad_step``-th step
    (counted from construction: a restored state does not reset it)."""

    def __init__(self, *, bad_step: int, **kw):
        super().__init__(**kw)
        self.bad_step, self.n_steps = bad_step, 0

    def step(self, actions):
        res = super().step(actions)
        self.n_steps += 1
        if self.n_steps == self.bad_step:
            res.rewards[1] = math.nan
        return res


@pytest.mark.parametrize("where", ["trunk", "branches"])
def test_vine_sampling_stops_at_a_non_finite_reward(where):
    """Vine's trunk and its branch rollouts pass the guard too."""
    from optexp.core.normalization import Identity
    from optexp.models.policies import make_policy
    from optexp.sampling.vine import VineSampler

    trunk = BadCartPole(num_envs=2, bad_step=7 if where == "trunk" else -1)
    branch = BadCartPole(num_envs=4, bad_step=3 if where == "branches" else -1)
    sampler = VineSampler(
        env=trunk,
        branch_env=branch,
        normalizer=Identity(),
        n_states=4,
        actions_per_state=2,
        rollout_len=5,
        trunk_len=10,
    )
    policy = make_policy(trunk.single_observation_space, trunk.single_action_space, hidden=(4,))
    step = 6 if where == "trunk" else 2
    with pytest.raises(
        NonFiniteError, match=f"non-finite reward at step {step} in sub-environment 1$"
    ):
        sampler.collect(policy)
