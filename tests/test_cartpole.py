"""The continuous cart-pole: [BSA83] physics, failure conditions, time limit, state restore."""

import math

import numpy as np

from optexp.envs import make_env
from optexp.envs.cartpole import ContinuousCartPole


def _reference_step(s, f):
    """A scalar transcription of Barto, Sutton and Anderson (1983), Euler step τ = 0.02 s."""
    x, xd, th, thd = s
    g, mc, mp, hl = 9.8, 1.0, 0.1, 0.5
    f = max(-10.0, min(10.0, f))
    temp = (f + mp * hl * thd**2 * math.sin(th)) / (mc + mp)
    thacc = (g * math.sin(th) - math.cos(th) * temp) / (
        hl * (4 / 3 - mp * math.cos(th) ** 2 / (mc + mp))
    )
    xacc = temp - mp * hl * thacc * math.cos(th) / (mc + mp)
    return [x + 0.02 * xd, xd + 0.02 * xacc, th + 0.02 * thd, thd + 0.02 * thacc]


def test_physics_matches_scalar_reference():
    env = ContinuousCartPole(num_envs=3)
    env.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(20):
        s0 = env.state.copy()
        a = rng.uniform(-15, 15, size=(3, 1))  # beyond ±10 N: clipped
        res = env.step(a)
        for i in range(3):
            if not (res.terminated[i] or res.truncated[i]):
                np.testing.assert_allclose(
                    env.state[i], _reference_step(s0[i], a[i, 0]), rtol=1e-12
                )
                np.testing.assert_allclose(res.final_obs[i], env.state[i], rtol=1e-6)


def test_failure_conditions_and_reward():
    env = ContinuousCartPole(num_envs=2)
    env.reset(seed=0)
    env.state[0] = [2.39, 1.0, 0.0, 0.0]  # crosses x = 2.4 this step
    env.state[1] = [0.0, 0.0, 0.2, 1.0]  # crosses 12° = 0.2094 rad this step
    res = env.step(np.zeros((2, 1)))
    assert res.terminated.all() and not res.truncated.any()
    assert (res.rewards == 1.0).all()
    assert abs(res.final_obs[0, 0]) > 2.4 and abs(res.final_obs[1, 2]) > 12 * math.pi / 180
    assert (np.abs(res.obs) <= 0.05).all()  # reset in the same step


def test_time_limit_truncates():
    env = ContinuousCartPole(num_envs=1, max_steps=5)
    env.reset(seed=0)
    env.state[:] = 0.0
    flags = []
    for _ in range(5):
        env.state[:] = 0.0
        r = env.step(np.zeros((1, 1)))
        flags.append((bool(r.terminated[0]), bool(r.truncated[0])))
    assert flags == [(False, False)] * 4 + [(False, True)]


def test_state_restore_is_exact():
    env = make_env("cartpole", 4, seed=3)
    rng = np.random.default_rng(0)
    acts = rng.uniform(-10, 10, size=(50, 4, 1))
    for a in acts[:10]:
        env.step(a)
    saved = env.get_state()
    first = [env.step(a).obs for a in acts[10:]]
    env.set_state(saved)
    second = [env.step(a).obs for a in acts[10:]]
    np.testing.assert_array_equal(np.array(first), np.array(second))


def test_hidden_velocities():
    env = make_env("cartpole", 2, seed=0, hide_velocities=True)
    assert env.step(np.zeros((2, 1))).obs.shape == (2, 2)


# Mutant: the whole-environment set_state restores the physics and RNGs but not the step counters.
def test_full_state_restore_keeps_the_time_limit():
    """Saved 3 steps before the time limit and restored into a fresh copy: it truncates on the
    same step, and everything after (the reset draw included) is the same."""
    env = make_env("cartpole", 2, seed=3, max_steps=8)
    zero = np.zeros((2, 1))
    for _ in range(5):
        env.step(zero)
    saved = env.get_state()
    first = [env.step(zero) for _ in range(6)]
    other = make_env("cartpole", 2, seed=99, max_steps=8)
    other.set_state(saved)
    second = [other.step(zero) for _ in range(6)]
    assert [bool(r.truncated[0]) for r in first] == [False, False, True, False, False, False]
    for r1, r2 in zip(first, second, strict=True):
        np.testing.assert_array_equal(r1.truncated, r2.truncated)
        np.testing.assert_array_equal(r1.terminated, r2.terminated)
        np.testing.assert_array_equal(r1.obs, r2.obs)
