"""SinglePathSampler on a scripted environment, and sec. 4.6.1's order of updates."""

import copy
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from optexp.config import make_config
from optexp.core.advantages import gae
from optexp.envs.base import StepResult
from optexp.envs.make import make_env
from optexp.run.build import build, build_algorithm
from optexp.sampling.single_path import SinglePathSampler


class Scripted:
    """Two sub-environments with scripted episode ends. Observation = (global step, episode
    count); sub-env 0 terminates every 3 steps, sub-env 1 is truncated every 4 steps; the
    reward is 10·env + step-in-episode; the state reached before a reset has observation
    (−1, −1) so it can be told from the reset observation."""

    num_envs = 2
    single_observation_space = gym.spaces.Box(-np.inf, np.inf, (2,), np.float64)
    single_action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)

    def __init__(self) -> None:
        self.t = 0
        self.k = np.zeros(2, dtype=np.int64)
        self.eps = np.zeros(2)

    def _obs(self) -> np.ndarray:
        return np.stack([np.full(2, float(self.t)), self.eps], 1)

    def reset(self, seed: int | None = None) -> np.ndarray:
        return self._obs()

    def step(self, actions: np.ndarray) -> StepResult:
        self.t += 1
        self.k += 1
        rewards = np.array([0.0, 10.0]) + self.k
        term = np.array([self.k[0] == 3, False])
        trunc = np.array([False, self.k[1] == 4])
        done = term | trunc
        final = self._obs()
        final[done] = -1.0
        self.k[done] = 0
        self.eps[done] += 1
        obs = self._obs()
        return StepResult(obs, rewards, term, trunc, np.where(done[:, None], final, obs))

    def get_state(self) -> dict[str, Any]:
        return {}

    def set_state(self, state: dict[str, Any]) -> None:
        pass

    def close(self) -> None:
        pass


def test_single_path_sampler_on_scripted_episodes():
    env = Scripted()
    sampler = SinglePathSampler(env=env, normalizer=None, seed=0)
    from optexp.models.policies import GaussianPolicy

    b = sampler.collect(
        GaussianPolicy(obs_dim=2, act_dim=1, hidden=()), 14
    )  # T = 7 steps of 2 envs
    assert b.obs.shape == (7, 2, 2)
    term, trunc = b.terminated.numpy(), b.truncated.numpy()
    # env 0 terminates at its 3rd and 6th step, env 1 is cut at its 4th
    np.testing.assert_array_equal(np.flatnonzero(term[:, 0]), [2, 5])
    np.testing.assert_array_equal(np.flatnonzero(trunc[:, 1]), [3])
    assert not term[:, 1].any() and not trunc[:, 0].any()
    # at an episode end next_obs is the state reached (−1, −1), not the reset observation
    for t, i in [(2, 0), (5, 0), (3, 1)]:
        np.testing.assert_array_equal(b.next_obs[t, i].numpy(), [-1.0, -1.0])
        np.testing.assert_array_equal(b.obs[t + 1, i].numpy(), [t + 1, b.obs[t + 1, i, 1]])
    # elsewhere next_obs is the next step's observation
    np.testing.assert_array_equal(b.next_obs[0, 0].numpy(), b.obs[1, 0].numpy())
    # within-episode timesteps restart after each end
    np.testing.assert_array_equal(b.timesteps[:, 0].numpy(), [0, 1, 2, 0, 1, 2, 0])
    np.testing.assert_array_equal(b.timesteps[:, 1].numpy(), [0, 1, 2, 3, 0, 1, 2])
    # raw rewards, and the returns of the episodes that ended, in order of ending
    np.testing.assert_array_equal(b.rewards[:, 1].numpy(), [11, 12, 13, 14, 11, 12, 13])
    assert b.episode_returns == [6.0, 50.0, 6.0] and b.episode_lengths == [3, 4, 3]
    # the next batch continues the open episodes
    b2 = sampler.collect(GaussianPolicy(obs_dim=2, act_dim=1, hidden=()), 2)
    assert int(b2.timesteps[0, 0]) == 1 and int(b2.timesteps[0, 1]) == 3


def test_policy_step_sees_the_value_function_before_its_refit():
    """Sec. 4.6.1: the advantages the policy step uses are GAE with V_φi; V_φi+1 is fitted
    after, and would have given different advantages."""
    cfg = make_config({"steps_per_iter": 2000, "num_envs": 4, "progress": False})
    c = build(cfg)
    algo = c.algo
    seen: dict[str, Any] = {}
    collect, step = algo.source.sampler.collect, algo.rule.step

    def spy_collect(policy, n):
        seen["batch"] = collect(policy, n)
        return seen["batch"]

    def spy_step(problem):
        seen["vf_at_step"] = copy.deepcopy(algo.vf)
        seen["scores"] = problem.batch.scores.clone()
        return step(problem)

    algo.source.sampler.collect = spy_collect
    algo.rule.step = spy_step
    vf_before = copy.deepcopy(algo.vf)
    c.algo.iteration()
    b = seen["batch"]

    def advantages(vf):
        with torch.no_grad():
            T, N = b.rewards.shape
            v = vf(b.flat(b.obs)).view(T, N)
            nv = vf(b.flat(b.next_obs)).view(T, N)
        return gae(b.rewards, v, nv, b.terminated, b.truncated, cfg.gamma, cfg.lam).reshape(-1)

    torch.testing.assert_close(seen["scores"], advantages(vf_before), rtol=0, atol=0)
    for p, q in zip(seen["vf_at_step"].parameters(), vf_before.parameters(), strict=True):
        assert torch.equal(p, q)
    after = advantages(algo.vf)
    assert not torch.allclose(after, seen["scores"])  # φ_i+1 differs and is not what was used
    c.env.close()


def test_state_restore_replays_identically_cartpole_and_mujoco():
    """save → steps → restore → the same actions give identical observations and rewards,
    across the end of an episode too (the reset draw is part of one sub-environment's state)."""
    import importlib.util

    ids = ["ContinuousCartPole-v0", "Pendulum-v1", "CartPole-v1"]
    if importlib.util.find_spec("mujoco") is not None:
        ids += ["Hopper-v5", "Swimmer-v5"]
    must_cross_reset = {"ContinuousCartPole-v0", "CartPole-v1", "Hopper-v5"}
    for env_id in ids:
        env = make_env(env_id, 2, seed=3)
        space = env.single_action_space
        space.seed(0)  # the same actions on every run
        for _ in range(5):
            env.step(np.stack([space.sample() for _ in range(2)]))
        saved = env.get_env_state(1)
        acts = [np.stack([space.sample() for _ in range(2)]) for _ in range(120)]
        first = [env.step(a) for a in acts]
        other = make_env(env_id, 2, seed=99)  # a different copy, put into the saved state
        other.set_env_state(0, saved)
        again = [other.step(np.stack([a[1], a[1]])) for a in acts]
        ends = 0
        for r1, r2 in zip(first, again, strict=True):
            assert r1.rewards[1] == r2.rewards[0], env_id
            assert r1.terminated[1] == r2.terminated[0], env_id
            assert r1.truncated[1] == r2.truncated[0], env_id
            np.testing.assert_array_equal(r1.obs[1], r2.obs[0], err_msg=env_id)
            ends += int(r1.terminated[1] or r1.truncated[1])
        if env_id in must_cross_reset:  # else the test would not see the reset draw
            assert ends >= 1, env_id
        env.close()
        other.close()


def test_cartpole_reset_streams_depend_on_seed_and_index_only():
    """Sub-environment i's reset draws are the same whatever num_envs is."""
    from optexp.envs.cartpole import ContinuousCartPole

    a, b = ContinuousCartPole(num_envs=2), ContinuousCartPole(num_envs=5)
    np.testing.assert_array_equal(a.reset(seed=5), b.reset(seed=5)[:2])
    # the next reset of sub-environment 1 alone (its episode ended): with one shared stream
    # the two would draw different positions of it
    a._reset_rows(np.array([False, True]))
    b._reset_rows(np.array([False, True, False, False, False]))
    np.testing.assert_array_equal(a.state[1], b.state[1])
    assert not np.array_equal(a.state[0], a.state[1])


def test_cartpole_state_from_an_older_version_is_refused():
    import pytest

    from optexp.envs.cartpole import ContinuousCartPole

    env = ContinuousCartPole(num_envs=2)
    env.reset(seed=0)
    old = {"state": env.state.copy(), "elapsed": env.elapsed.copy(), "rng": {}}
    with pytest.raises(ValueError, match="older optexp"):
        env.set_state(old)
    with pytest.raises(ValueError, match="has 2 sub-environments, this environment has 3"):
        ContinuousCartPole(num_envs=3).set_state(env.get_state())


def test_vine_refuses_an_environment_that_cannot_restore():
    import pytest

    from optexp.envs.base import EnvError, check_restorable

    env = Scripted()
    with pytest.raises(EnvError, match="cannot save and restore its state"):
        check_restorable(env, "Scripted-v0")


def _cartpole_2x2():
    import gymnasium as gym

    return gym.wrappers.ReshapeObservation(gym.make("CartPole-v1"), (2, 2))


def test_observations_of_any_shape_train(tmp_path):
    """A [2, 2] observation space goes through sampling, normalization, policy, V and resume."""
    import optexp

    kw = {"iters": 2, "steps_per_iter": 512, "num_envs": 2, "progress": False}
    res = optexp.train(env=_cartpole_2x2, out=str(tmp_path / "a"), **kw)
    assert len(res.rows) == 2 and res.rows[-1]["step_accepted"] == 1.0
    from optexp.config import make_config
    from optexp.run.build import build

    c = build(make_config({"env": _cartpole_2x2, **kw}))
    b = c.algo.source.sampler.collect(c.policy, 64)
    assert b.obs.shape == (32, 2, 2, 2)
    c.env.close()


# --- the SampleSource protocol (sampling/protocol.py) -----------------------------------------
TINY = {"env": "ContinuousCartPole-v0", "steps_per_iter": 100, "num_envs": 2, "progress": False}
TINY_VINE = {
    "vine_trunk_len": 50,
    "vine_q_values": 20,
    "vine_rollout_len": 10,
    "vine_branch_envs": 4,
}


def test_both_sources_satisfy_the_sampler_protocol_and_restore_exactly():
    """SinglePathGAE and VineSampler are SampleSources: collect(policy) -> Sample (one argument),
    and set_state(get_state()) makes the next collect repeat bit for bit."""
    import inspect

    from optexp.data import Sample, UpdateBatch
    from optexp.sampling import SampleSource, check_source
    from optexp.sampling.gae import SinglePathGAE
    from optexp.sampling.vine import VineSampler

    for sampling, kind in (("single_path", SinglePathGAE), ("vine", VineSampler)):
        vine = TINY_VINE if sampling == "vine" else {}
        tiny = {k: v for k, v in TINY.items() if not (vine and k == "steps_per_iter")}
        cfg = make_config({**tiny, **vine, "sampling": sampling})
        algo = build_algorithm(cfg, make_env(cfg.env, cfg.num_envs, seed=0))[0]
        src = algo.source
        assert type(src) is kind
        assert isinstance(src, SampleSource) and check_source(src) is src
        assert list(inspect.signature(src.collect).parameters) == ["policy"]
        assert src.normalizer is algo.normalizer
        state = copy.deepcopy(src.get_state())
        first = src.collect(algo.policy)
        assert isinstance(first, Sample) and isinstance(first.batch, UpdateBatch)
        assert first.batch.obs.shape[1:] == (4,) and first.env_steps > 0
        src.set_state(state)
        again = src.collect(algo.policy)
        for name in ("obs", "actions", "scores"):
            assert torch.equal(getattr(first.batch, name), getattr(again.batch, name)), name
        assert first.env_steps == again.env_steps


def test_a_raw_sampler_is_refused_as_a_source_with_one_line():
    """SinglePathSampler has collect(policy, n_steps) -> Batch: the same member names, but not
    a SampleSource; the algorithm refuses it (and an object missing a member) at construction."""
    import pytest

    from optexp.sampling import check_source

    raw = SinglePathSampler(env=make_env("cartpole", 2, seed=0), seed=0)
    with pytest.raises(TypeError, match=r"collect must take exactly the policy.*n_steps"):
        check_source(raw)

    class NoRestore:
        normalizer = None

        def collect(self, policy):
            return None

        def get_state(self):
            return {}

    with pytest.raises(TypeError, match="NoRestore is not a SampleSource: it has no 'set_state'"):
        check_source(NoRestore())
