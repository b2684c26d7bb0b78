"""``--vec-env batch`` equals Gymnasium's v5 tasks transition by transition (obs, reward,
terminated, truncated, final_obs) for a fixed action sequence over several episodes with resets."""

from __future__ import annotations

import numpy as np
import pytest

from optexp.envs import make_env
from optexp.envs.backends import resolve_backend
from optexp.errors import EnvError

pytest.importorskip("mujoco.batch")

from optexp.envs.mujoco_batch import TASKS

# (id, gym.make kwargs, steps): short time limits where random actions never terminate, so every
# task sees several resets; 2 threads so the thread pool is exercised
CASES = [
    ("Hopper-v5", {}, 120),
    ("Hopper-v5", {"healthy_state_range": (-2.0, 2.0)}, 60),  # the state test, and kwargs
    ("Walker2d-v5", {}, 120),
    ("Swimmer-v5", {"max_episode_steps": 25}, 80),
    ("HalfCheetah-v5", {"max_episode_steps": 25}, 80),
    ("Ant-v5", {"max_episode_steps": 25}, 60),
    ("Ant-v5", {}, 400),  # no time limit in reach: every end is a fall (the healthy-z test)
    ("Humanoid-v5", {}, 60),
    ("HumanoidStandup-v5", {"max_episode_steps": 20}, 50),
    ("InvertedPendulum-v5", {}, 60),
    ("InvertedDoublePendulum-v5", {}, 60),
    ("Reacher-v5", {"max_episode_steps": 20}, 60),
]


def _pair(env_id: str, kw: dict, n: int, seed: int):
    ref = make_env(env_id, n, seed=seed, backend="gymnasium", **kw)
    bat = make_env(env_id, n, seed=seed, backend="batch", **kw)
    return ref, bat


def _assert_same(a, b, what: str) -> None:
    np.testing.assert_array_equal(a, b, err_msg=what, strict=True)


@pytest.mark.parametrize(
    ("env_id", "kw", "steps"), CASES, ids=[f"{c[0]}{c[1] or ''}" for c in CASES]
)
def test_batch_equals_gymnasium(env_id: str, kw: dict, steps: int) -> None:
    n = 3
    ref, bat = _pair(env_id, kw, n, seed=7)
    _assert_same(ref.reset(seed=7), bat.reset(seed=7), "reset obs")
    space = ref.single_action_space
    rng = np.random.default_rng(0)
    # a little beyond the bounds, to exercise the clipping
    acts = rng.uniform(1.2 * space.low, 1.2 * space.high, size=(steps, n, *space.shape))
    ends = 0
    for t, a in enumerate(acts):
        r, b = ref.step(a), bat.step(a)
        for f in ("obs", "rewards", "terminated", "truncated", "final_obs"):
            _assert_same(getattr(r, f), getattr(b, f), f"{env_id} step {t}: {f}")
        ends += int((r.terminated | r.truncated).sum())
    assert ends >= 2 * n, f"{env_id}: only {ends} episode ends; the resets are not exercised"
    ref.close()
    bat.close()


def test_float32_actions_and_unseeded_reset() -> None:
    ref, bat = _pair("Hopper-v5", {}, 2, seed=3)
    a = np.random.default_rng(1).uniform(-1, 1, size=(40, 2, 3)).astype(np.float32)
    for x in a:
        r, b = ref.step(x), bat.step(x)
        _assert_same(r.rewards, b.rewards, "float32 rewards")
        _assert_same(r.obs, b.obs, "float32 obs")
    _assert_same(ref.reset(), bat.reset(), "reset without a seed continues the streams")


@pytest.mark.parametrize("env_id", ["Hopper-v5", "Ant-v5"])
def test_state_restore_per_env_and_resume(env_id: str) -> None:
    """States have GymVecEnv's format; a sub-environment state restored into another copy
    continues as in Gymnasium; a whole state restored replays the same steps (where no derived
    field is read before the step: Ant's reward reads the body position MuJoCo left one substep
    behind, which a restore recomputes at the state, in Gymnasium's backend too)."""
    n = 3
    ref, bat = _pair(env_id, {}, n, seed=5)
    space = ref.single_action_space
    rng = np.random.default_rng(2)
    for a in rng.uniform(space.low, space.high, size=(15, n, *space.shape)):
        ref.step(a)
        bat.step(a)
    s_ref, s_bat = ref.get_env_state(0), bat.get_env_state(0)
    assert s_ref["rng"] == s_bat["rng"] and s_ref["elapsed"] == s_bat["elapsed"]
    _assert_same(s_ref["mujoco"], s_bat["mujoco"], "physics state")
    whole = bat.get_state()
    ref.set_env_state(2, s_bat)
    bat.set_env_state(2, s_bat)
    acts = rng.uniform(space.low, space.high, size=(40, n, *space.shape))
    first = []
    for t, a in enumerate(acts):
        r, b = ref.step(a), bat.step(a)
        first.append(b)
        for f in ("obs", "rewards", "terminated", "truncated"):
            _assert_same(getattr(r, f), getattr(b, f), f"after restore, step {t}: {f}")
    if env_id == "Ant-v5":
        return
    bat.set_state(whole)
    bat.set_env_state(2, s_bat)
    for a, r in zip(acts, first, strict=True):
        b = bat.step(a)
        _assert_same(r.obs, b.obs, "resumed obs")
        _assert_same(r.rewards, b.rewards, "resumed rewards")


def test_refusals_and_auto() -> None:
    with pytest.raises(EnvError, match="batch cannot run Pusher-v5"):
        resolve_backend("Pusher-v5", "batch")
    with pytest.raises(EnvError, match="batch cannot run CartPole-v1"):
        resolve_backend("CartPole-v1", "batch")
    assert resolve_backend("CartPole-v1", "auto").name == "gymnasium"
    assert resolve_backend("Pusher-v5", "auto").name == "gymnasium"
    with pytest.raises(EnvError, match="does not render"):
        make_env("Hopper-v5", 1, backend="batch", render_mode="rgb_array")
    with pytest.raises(EnvError, match="actions of shape"):
        make_env("Hopper-v5", 2, backend="batch").step(np.zeros((3, 3)))
    assert set(TASKS) == {c[0] for c in CASES}  # every task it claims is tested


def test_auto_says_once_which_mujoco_tasks_fall_back(capsys) -> None:
    from optexp.envs import mujoco_batch

    mujoco_batch._told.clear()
    for _ in range(2):
        assert resolve_backend("Pusher-v5", "auto").name == "gymnasium"
        assert resolve_backend("ThesisHopper-v0", "auto").name == "gymnasium"
        assert resolve_backend("CartPole-v1", "auto").name == "gymnasium"
        assert resolve_backend("Hopper-v5", "auto").name == "batch"
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 2, err
    assert err[0].startswith("optexp: Pusher-v5 runs on --vec-env gymnasium (batch: ")
    assert "ThesisHopper-v0" in err[1]
