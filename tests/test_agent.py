"""Daily use: optexp.load(run).predict, the exported acting network, videos, plots over seeds."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import torch

import optexp
from optexp.cli import main
from optexp.core.normalization import RunningNormalizer
from optexp.run.checkpoint import load_latest
from optexp.run.plots import mean_and_stderr

SMALL = {"steps_per_iter": 400, "num_envs": 2, "progress": False}


@pytest.fixture(scope="module")
def cartpole_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("agent") / "run"
    optexp.train(out=str(d), iters=2, **SMALL)
    return d


@pytest.fixture(scope="module")
def discrete_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("agent") / "cp1"
    optexp.train(
        env="CartPole-v1", out=str(d), iters=1, policy_hidden=(8,), vf_hidden=(8,), **SMALL
    )
    return d


def _observations(n: int, dim: int, seed: int = 0) -> np.ndarray:
    """Random observations, some far outside the training range (the normalizer clips them)."""
    g = np.random.default_rng(seed)
    x = g.normal(size=(n, dim)).astype(np.float32)
    x[: n // 4] *= 1000.0
    return x


def test_predict_applies_the_normalizer_and_matches_the_checkpoint(cartpole_run):
    """predict(obs) = clip(mean_net(normalize(obs))) computed by hand from the checkpoint."""
    agent = optexp.load(cartpole_run)
    state = load_latest(cartpole_run).state["components"]
    norm = RunningNormalizer(4)
    norm.load_state_dict(state["sampler"]["normalizer"])
    assert norm.count > 0 and not np.allclose(norm.mean, 0)  # a non-trivial normalizer
    obs = _observations(64, 4)
    W = state["policy"]["mean_net.0.weight"].numpy()  # the linear cart-pole policy
    b = state["policy"]["mean_net.0.bias"].numpy()
    want = np.clip(norm(obs) @ W.T + b, -10.0, 10.0)
    got = agent.predict(obs, deterministic=True)
    np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)
    assert got.shape == (64, 1) and agent.predict(obs[0]).shape == (1,)
    # batched = one at a time, to float32 rounding: torch does not promise batch-invariant
    # results (on an AVX-512 machine a batch of one takes another matmul kernel)
    for i in (0, 17, 63):
        np.testing.assert_allclose(agent.predict(obs[i]), got[i], rtol=1e-6, atol=1e-6)
    s1 = agent.predict(obs, deterministic=False)
    assert s1.shape == (64, 1) and not np.array_equal(s1, got)
    with pytest.raises(ValueError, match=r"obs must have shape \[4\] or \[B, 4\], got \[3\]"):
        agent.predict(np.zeros(3))


@pytest.mark.parametrize("run", ["cartpole_run", "discrete_run"])
def test_export_gives_identical_actions(run, request, tmp_path):
    d = request.getfixturevalue(run)
    agent = optexp.load(d)
    path = agent.export(tmp_path / "policy.pt2")
    module = torch.export.load(str(path)).module()
    obs = _observations(50, agent.obs_dim, seed=1)
    with torch.no_grad():
        exported = module(torch.from_numpy(obs)).numpy()
        one = module(torch.from_numpy(obs[:1])).numpy()[0]
    assert np.array_equal(exported, agent.predict(obs))
    assert np.array_equal(one, agent.predict(obs[0]))


def test_export_message_and_network_keep_the_observation_shape(tmp_path, capsys):
    """A ``[2, 3]`` observation: the export says ``obs [B, 2, 3]`` (not the flat size) and the
    exported network takes that shape."""
    d = tmp_path / "shaped"
    optexp.train(
        env="optexp_test_envs:optexp_test_envs/ShapedObs-v0",
        out=str(d),
        iters=1,
        steps_per_iter=100,
        num_envs=2,
        progress=False,
    )
    main(["export", str(d), str(tmp_path / "s.pt2")])
    assert "obs [B, 2, 3] float32" in capsys.readouterr().out
    module = torch.export.load(str(tmp_path / "s.pt2")).module()
    obs = np.random.default_rng(0).normal(size=(5, 2, 3)).astype(np.float32)
    with torch.no_grad():
        assert np.array_equal(module(torch.from_numpy(obs)).numpy(), optexp.load(d).predict(obs))


def test_export_through_cli(cartpole_run, tmp_path, capsys):
    main(["export", str(cartpole_run), str(tmp_path / "a.pt2")])
    assert "exported" in capsys.readouterr().out and (tmp_path / "a.pt2").stat().st_size > 0


def test_discrete_predict_returns_ints(discrete_run):
    agent = optexp.load(discrete_run)
    a = agent.predict(_observations(5, 4))
    assert a.dtype == np.int64 and a.shape == (5,) and set(a.tolist()) <= {0, 1}


def test_evaluate_video_cartpole_gif_and_mp4(cartpole_run, tmp_path, capsys):
    import imageio.v2 as imageio

    main(["evaluate", str(cartpole_run), "--episodes", "1", "--video", str(tmp_path / "v.gif")])
    frames = imageio.mimread(tmp_path / "v.gif")
    assert len(frames) > 5 and frames[0].shape[:2] == (240, 480)
    pytest.importorskip("imageio_ffmpeg")
    main(["evaluate", str(cartpole_run), "--episodes", "1", "--video", str(tmp_path / "v.mp4")])
    assert (tmp_path / "v.mp4").stat().st_size > 1000
    assert "video:" in capsys.readouterr().out


def test_evaluate_video_mujoco_headless(tmp_path):
    """MuJoCo renders headless (MUJOCO_GL=egl); skipped where no GL backend exists."""
    pytest.importorskip("mujoco")
    from optexp.run.evaluate import record_video

    d = tmp_path / "ip"
    optexp.train(
        env="InvertedPendulum-v5",
        out=str(d),
        iters=1,
        steps_per_iter=256,
        num_envs=2,
        policy_hidden=(8,),
        vf_hidden=(8,),
        progress=False,
    )
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        info = record_video(optexp.load(d), tmp_path / "ip.gif", max_frames=20)
    except optexp.ConfigError as e:  # EnvError is not a ConfigError; only the GL case skips
        raise AssertionError(e) from None
    except Exception as e:
        if "render" in str(e):
            pytest.skip(f"no headless GL here: {e}")
        raise
    assert 0 < info["frames"] <= 20 and info["returns"][0] > 0


def test_mean_and_stderr_closed_form():
    x = np.array([0.0, 1.0, 2.0])
    ys = [np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 5.0]), np.array([2.0, 5.0, 1.0])]
    gx, mean, se = mean_and_stderr([x, x, x], ys)
    assert np.array_equal(gx, x)
    np.testing.assert_allclose(mean, [2.0, 3.0, 3.0])
    # sample std (ddof 1) / sqrt(3): [1, sqrt(3), 2] / sqrt(3)
    np.testing.assert_allclose(se, np.array([1.0, math.sqrt(3.0), 2.0]) / math.sqrt(3.0))
    # different x grids: interpolated on the shared range [1, 2]
    gx, mean, _ = mean_and_stderr(
        [np.array([0.0, 2.0]), np.array([1.0, 3.0])], [np.array([0.0, 2.0]), np.array([10.0, 30.0])]
    )
    np.testing.assert_allclose(gx, [1.0, 2.0])
    np.testing.assert_allclose(mean, [(1.0 + 10.0) / 2, (2.0 + 20.0) / 2])


def test_plot_over_seeds_draws_mean_band(tmp_path, capsys):
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    from optexp.run import plots

    runs = []
    for s in (0, 1, 2):
        d = tmp_path / f"s{s}"
        optexp.train(out=str(d), iters=2, seed=s, **SMALL)
        runs.append(str(d))
    captured = {}
    real = plt.Axes.fill_between

    def spy(self, x, lo, hi, **kw):
        captured["band"] = (np.asarray(x), np.asarray(lo), np.asarray(hi))
        return real(self, x, lo, hi, **kw)

    plt.Axes.fill_between = spy
    try:
        plots.plot_runs(runs, tmp_path / "seeds.png")
    finally:
        plt.Axes.fill_between = real
    rows = [optexp.run.logger.read_progress(tmp_path / f"s{s}" / "progress.csv") for s in range(3)]
    y = np.array([[r["return_mean"] for r in rs] for rs in rows])
    _x, lo, hi = captured["band"]
    np.testing.assert_allclose((lo + hi) / 2, y.mean(0))
    np.testing.assert_allclose((hi - lo) / 2, y.std(0, ddof=1) / math.sqrt(3))
    assert (tmp_path / "seeds.png").stat().st_size > 1000


def test_each_run_seed_is_evaluated_on_its_own_starts(tmp_path):
    """Runs with different seeds (below DISJOINT_SEEDS) start their evaluation episodes from
    disjoint reset seeds (the old ``seed + 1,000,003`` gave runs 0 and 1 nine of the same ten
    starts), and evaluate()'s default is that seed (a run of seed 3, where the old rule
    differs)."""
    from optexp.run.evaluate import DISJOINT_SEEDS, eval_seed, evaluate

    first = np.array([eval_seed(s) for s in range(DISJOINT_SEEDS)], dtype=np.int64)
    assert (np.diff(first) >= 100_000).all() and first[-1] + 100_000 < 2**31
    run = tmp_path / "s3"
    optexp.train(
        env="CartPole-v1", out=str(run), iters=1, seed=3, policy_hidden=(8,), vf_hidden=(8,),
        **SMALL,
    )  # fmt: skip
    one = ("deterministic",)
    default = evaluate(run, episodes=3, modes=one)
    assert default == evaluate(run, episodes=3, modes=one, seed=eval_seed(3))
    assert default != evaluate(run, episodes=3, modes=one, seed=3 + 1_000_003)


def test_evaluate_counts_the_episodes_that_end_by_termination(discrete_run, tmp_path):
    """falls = episodes that ended by termination: every one for an untrained CartPole policy
    (it falls long before the 500-step limit), none on a cart-pole cut at 5 steps."""
    from optexp.run.evaluate import evaluate

    ev = evaluate(discrete_run, episodes=4)
    for mode in ("stochastic", "deterministic"):
        assert ev[mode]["falls"] == 4.0 and ev[mode]["length_mean"] < 500
    short = tmp_path / "short"
    optexp.train(out=str(short), iters=1, env_kwargs={"max_steps": 5}, **SMALL)
    ev = evaluate(short, episodes=4)
    for mode in ("stochastic", "deterministic"):
        assert ev[mode]["falls"] == 0.0 and ev[mode]["length_mean"] == 5.0
