"""``--backend``: the options are checked without Ray, and nothing imports Ray unless it is
chosen (the Ray sampler itself is tested in test_ray.py)."""

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from optexp.config import ConfigError, make_config
from optexp.sampling.numpy_actor import NumpyActor
from optexp.sampling.ray_sampler import split


def test_a_local_run_and_grid_never_import_ray(tmp_path):
    code = textwrap.dedent(
        f"""
        import sys
        import optexp
        from optexp.experiments.grid import Cell, run_grid
        from optexp.experiments import cli
        optexp.train(env="cartpole", iters=1, steps_per_iter=200, num_envs=2,
                     out={str(tmp_path / "run")!r}, progress=False)
        run_grid([Cell("cartpole", "trpo", 0, dict(env="cartpole", iters=1,
                  steps_per_iter=100, num_envs=1))], {str(tmp_path / "grid")!r})
        assert "ray" not in sys.modules, sorted(m for m in sys.modules if "ray" in m)
        print("no ray")
        """
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "no ray" in r.stdout


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"workers": 3}, r"--workers 3 has no effect .* read with --backend ray"),
        ({"ray_address": "auto"}, r"--ray-address 'auto' has no effect .* with --backend ray"),
        ({"backend": "ray", "algo": "cem"}, r"--backend 'ray' has no effect with --algo cem"),
        (
            {"backend": "ray", "sampling": "vine"},
            r"--backend 'ray' has no effect .*--sampling vine",
        ),
        ({"backend": "ray", "workers": 5, "num_envs": 4}, r"--workers 5 is more than num_envs 4"),
        ({"backend": "dask"}, r"backend"),
    ],
)
def test_bad_backend_options_are_one_line_errors(overrides, match):
    base = {"env": "cartpole", "num_envs": 4}
    with pytest.raises(ConfigError, match=match):
        make_config({**base, **overrides})


def test_ray_options_are_accepted_with_the_ray_backend():
    cfg = make_config(
        {"env": "cartpole", "num_envs": 4, "steps_per_iter": 400, "backend": "ray", "workers": 4}
    )
    assert (cfg.backend, cfg.workers, cfg.ray_address) == ("ray", 4, "")


def test_split_is_contiguous_and_even():
    assert split(5, 2) == [(0, 3), (3, 5)]
    assert split(8, 3) == [(0, 3), (3, 6), (6, 8)]
    assert split(4, 4) == [(0, 1), (1, 2), (2, 3), (3, 4)]
    with pytest.raises(ConfigError, match="between 1 and num_envs 2"):
        split(2, 3)


def test_noise_drawn_for_a_whole_batch_equals_step_by_step_draws():
    """The driver draws ``[T, N, ·]`` at once; the local sampler draws ``[N, ·]`` per step."""
    from optexp.models.policies import CategoricalPolicy, GaussianPolicy

    for policy in (GaussianPolicy(obs_dim=3, act_dim=2), CategoricalPolicy(obs_dim=3, n=4)):
        actor = NumpyActor.from_policy(policy)
        assert actor is not None
        obs = np.random.default_rng(1).standard_normal((5, 3))
        step_rng, batch_rng = np.random.default_rng(7), np.random.default_rng(7)
        steps = [actor.act(obs, step_rng) for _ in range(6)]
        noise = actor.noise(batch_rng, (6, 5))
        for t, (a, logp) in enumerate(steps):
            a2, logp2 = actor.act_with(obs, noise[t])
            np.testing.assert_array_equal(a, a2)
            np.testing.assert_array_equal(logp, logp2)
