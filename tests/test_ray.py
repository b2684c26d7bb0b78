"""``--backend ray`` on a local Ray: the same batches as the local sampler, whatever the number of
workers; a killed actor is replaced and its share collected again; grid cells as Ray tasks.

One local Ray for the module (starting one costs ~10-20 s); skipped when the ``ray`` extra is
not installed.
"""

import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch

ray = pytest.importorskip("ray", reason="the ray extra is not installed (pip install -e '.[ray]')")

from optexp.core.normalization import RunningNormalizer  # noqa: E402
from optexp.envs.make import make_env  # noqa: E402
from optexp.models.policies import make_policy  # noqa: E402
from optexp.sampling.ray_sampler import RaySampler  # noqa: E402
from optexp.sampling.single_path import SinglePathSampler  # noqa: E402

FIELDS = ("obs", "next_obs", "actions", "log_probs", "rewards", "terminated", "truncated")


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    if not ray.is_initialized():
        src = str(Path(__file__).resolve().parents[1] / "src")  # the workers import this tree
        path = os.pathsep.join(p for p in (src, os.environ.get("PYTHONPATH", "")) if p)
        ray.init(
            num_cpus=4,
            include_dashboard=False,
            runtime_env={"env_vars": {"PYTHONPATH": path}},
        )
    yield
    ray.shutdown()


def _sampler(env_id, n, *, workers=None, obs_norm=False, gamma=0.99, seed=3):
    env = make_env(env_id, n, seed=seed)
    norm = RunningNormalizer(env.single_observation_space.shape) if obs_norm else None
    if workers is None:
        return env, SinglePathSampler(env=env, normalizer=norm, seed=seed, reward_scale_gamma=gamma)
    s = RaySampler(
        env=env, env_id=env_id, workers=workers, normalizer=norm, seed=seed,
        reward_scale_gamma=gamma,
    )  # fmt: skip
    return env, s


def _batches(sampler, policy, n_batches, steps):
    """``n_batches`` batches, the policy perturbed (seeded) between them as an update would."""
    g = torch.Generator().manual_seed(0)
    out = []
    for _ in range(n_batches):
        out.append(sampler.collect(policy, steps))
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))
    return out


def _policy(env):
    torch.manual_seed(0)
    return make_policy(env.single_observation_space, env.single_action_space)


def _assert_same(a, b):
    for x, y in zip(a, b, strict=True):
        for k in (*FIELDS, "timesteps"):
            assert torch.equal(getattr(x, k), getattr(y, k)), k
        assert x.episode_returns == y.episode_returns
        assert x.episode_lengths == y.episode_lengths


def test_ray_batches_equal_the_local_samplers_and_survive_a_killed_actor(monkeypatch):
    """Hopper-v5, 5 environments over 2 actors (3 + 2), reward scaling on: three batches bit
    for bit the local sampler's; then one actor is killed (SIGKILL) while the next batch is in
    flight: it is replaced, its share collected again, and the batches stay the local ones."""
    pytest.importorskip("mujoco", reason="the mujoco extra is not installed")
    env, local = _sampler("Hopper-v5", 5)
    ref = _batches(local, _policy(env), 5, 1500)
    assert sum(len(b.episode_returns) for b in ref) > 5  # episodes end and reset within batches
    env, s = _sampler("Hopper-v5", 5, workers=2)
    policy = _policy(env)
    g = torch.Generator().manual_seed(0)
    got = []

    def step_policy():
        with torch.no_grad():
            for p in policy.parameters():
                p.add_(0.05 * torch.randn(p.shape, generator=g))

    for _ in range(3):
        got.append(s.collect(policy, 1500))
        step_policy()
    _assert_same(got, ref[:3])

    # kill actor 1 once the batch's tasks are submitted, before the driver waits for them
    pid = s.worker_pids()[1]
    real = s.ray

    class KillFirst:
        killed = False

        def __getattr__(self, name):
            return getattr(real, name)

        def wait(self, *a, **k):
            if not KillFirst.killed:
                KillFirst.killed = True
                os.kill(pid, signal.SIGKILL)
            return real.wait(*a, **k)

    monkeypatch.setattr(s, "ray", KillFirst())
    got.append(s.collect(policy, 1500))
    assert KillFirst.killed and s.replacements == 1
    assert got[-1].num_steps == 1500
    assert s.worker_pids()[1] != pid
    step_policy()
    got.append(s.collect(policy, 1500))  # the replacement goes on where the dead one stopped
    _assert_same(got, ref)
    s.close()


def test_the_batch_does_not_depend_on_the_number_of_workers_and_resumes_on_another():
    """The thesis cart-pole with the running observation normalizer (frozen within a batch on
    Ray): 1 and 3 workers give the same batches and normalizer; the state after a batch,
    loaded into a sampler with another number of workers, gives the same next batch."""
    env, s3 = _sampler("cartpole", 4, workers=3, obs_norm=True)
    policy = _policy(env)
    a1 = s3.collect(policy, 400)
    state = s3.get_state()
    a2 = s3.collect(policy, 400)
    env, s1 = _sampler("cartpole", 4, workers=1, obs_norm=True)
    b1 = s1.collect(_policy(env), 400)
    _assert_same([a1], [b1])
    np.testing.assert_array_equal(s1.normalizer.mean, state["normalizer"]["sum"] / 404)
    s1.set_state(state)
    _assert_same([a2], [s1.collect(policy, 400)])
    assert s1.normalizer.state_dict()["count"] == s3.normalizer.state_dict()["count"] == 804
    np.testing.assert_array_equal(s1.normalizer.var, s3.normalizer.var)
    s1.close()
    s3.close()


def test_a_ray_run_matches_the_local_run_and_resumes(tmp_path):
    """optexp.train with --backend ray: the local run's progress rows (observations not
    normalized), also across a resume with another --workers."""
    import optexp

    opts = {
        "env": "cartpole", "num_envs": 4, "steps_per_iter": 400, "normalize_obs": False,
        "normalize_rewards": True, "progress": False,
    }  # fmt: skip
    local = optexp.train(iters=3, out=str(tmp_path / "local"), **opts)
    run = tmp_path / "ray"
    optexp.train(iters=2, out=str(run), backend="ray", workers=2, **opts)
    resumed = optexp.train(resume=run, iters=3, workers=1, progress=False)
    timing = {"wall_time", "time_sampling", "time_policy", "time_value", "steps_per_second"}
    from optexp.run.logger import is_timing

    keep = [k for k in local.rows[0] if k not in timing and not is_timing(k)]
    assert len(resumed.rows) == 3
    for x, y in zip(local.rows, resumed.rows, strict=True):
        assert {k: repr(x[k]) for k in keep} == {k: repr(y[k]) for k in keep}  # NaN == NaN


def test_grid_cells_run_as_ray_tasks_and_a_rerun_skips_them(tmp_path):
    from optexp.experiments.grid import DONE, Cell, run_grid

    tiny = {"env": "cartpole", "iters": 1, "steps_per_iter": 200, "num_envs": 1}
    cells = [Cell("cartpole", "trpo", s, dict(tiny)) for s in (0, 1)]
    res = run_grid(cells, tmp_path, workers=2, backend="ray")
    assert sorted(r["seed"] for r in res) == [0, 1]
    assert all("error" not in r for r in res), res
    assert all((c.folder(tmp_path) / DONE).is_file() for c in cells)
    assert run_grid(cells, tmp_path, workers=2, backend="ray") == []  # finished: nothing runs


def test_the_ray_sampler_reports_the_local_samplers_return_scale():
    """adv_scale_floor reads the sampler's running return scale: under --backend ray it must be
    the local one (it was None there, which turned the floor off)."""
    env = make_env("cartpole", 4, seed=1)
    local = SinglePathSampler(env=env, seed=1, return_gamma=0.99)
    s = RaySampler(env=make_env("cartpole", 4, seed=1), env_id="cartpole", workers=2, seed=1,
                   return_gamma=0.99)  # fmt: skip
    policy = _policy(env)
    a, b = local.collect(policy, 400), s.collect(policy, 400)
    _assert_same([a], [b])  # raw rewards: no scaling asked
    assert s.return_scale is not None
    assert s.return_scale == local.return_scale
    s.close()
