"""Gymnasium environments by id: discrete, continuous and MuJoCo, through the same trainer."""

import numpy as np
import pytest

import optexp
from optexp.envs import make_env

SMALL = {"iters": 2, "steps_per_iter": 512, "num_envs": 2, "progress": False}


@pytest.mark.parametrize("env", ["CartPole-v1", "Pendulum-v1"])
def test_classic_control_trains(tmp_path, env):
    res = optexp.train(env=env, out=str(tmp_path / env), **SMALL)
    assert len(res.rows) == 2


def test_pendulum_truncation_gives_final_obs():
    env = make_env("Pendulum-v1", 2, seed=0)
    for _ in range(200):
        res = env.step(np.zeros((2, 1)))
    assert res.truncated.all() and not res.terminated.any()
    assert not np.array_equal(res.obs, res.final_obs)


def test_hopper_resume_bit_for_bit(tmp_path):
    pytest.importorskip("mujoco")
    kw = {"env": "Hopper-v5", "steps_per_iter": 256, "num_envs": 2, "progress": False}
    full = optexp.train(out=str(tmp_path / "full"), iters=3, **kw)
    optexp.train(out=str(tmp_path / "part"), iters=1, **kw)
    resumed = optexp.train(resume=tmp_path / "part", iters=3, progress=False)
    drop = {"wall_time", "time_sampling", "time_policy", "time_value", "steps_per_second"}
    strip = lambda rows: [{k: v for k, v in r.items() if k not in drop} for r in rows]
    assert strip(resumed.rows) == strip(full.rows)
