"""Chapter 4 through the trainer: value targets and the "No VF" baseline reach the update batch."""

import math

import pytest
import torch

import optexp
from optexp.config import ConfigError, make_config
from optexp.core.advantages import gae, value_targets
from optexp.envs.make import make_env
from optexp.models.policies import GaussianPolicy
from optexp.models.values import ValueFunction
from optexp.run.checkpoint import load_latest
from optexp.sampling.gae import SinglePathGAE, complete_segments
from optexp.sampling.single_path import SinglePathSampler

GAMMA, LAM = 0.9, 0.7


class _Spy(SinglePathSampler):
    """Keeps the last raw batch, so a test can recompute what the update should read."""

    def collect(self, policy, n_steps):
        self.last = super().collect(policy, n_steps)
        return self.last


def _source(vf_target="td_lambda", baseline="value_function", steps=120, envs=3):
    torch.manual_seed(0)
    env = make_env("ContinuousCartPole-v0", envs, seed=3)
    vf = None if baseline == "time" else ValueFunction(4, hidden=(8,))
    src = SinglePathGAE(
        sampler=_Spy(env=env, seed=1),
        vf=vf,
        steps=steps,
        gamma=GAMMA,
        lam=LAM,
        vf_target=vf_target,
        baseline=baseline,
    )
    return src, GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=0.5)


def _vf_inputs(src):
    b = src.sampler.last
    T, N = b.rewards.shape
    with torch.no_grad():
        v = src.vf(b.flat(b.obs)).view(T, N)
        nv = src.vf(b.flat(b.next_obs)).view(T, N)
    return b, v, nv


@pytest.mark.parametrize(("flag", "kind"), [("td_lambda", "td_lambda"), ("monte_carlo", "mc")])
def test_value_target_choice_reaches_the_value_fit(flag, kind):
    src, pol = _source(vf_target=flag)
    for _ in range(2):  # the second batch starts inside episodes begun in the first
        s = src.collect(pol)
        b, v, nv = _vf_inputs(src)
        want = value_targets(kind, b.rewards, v, nv, b.terminated, b.truncated, GAMMA, LAM)
        torch.testing.assert_close(s.value_targets, want.reshape(-1))
        adv = gae(b.rewards, v, nv, b.terminated, b.truncated, GAMMA, LAM)  # Eq. (26) either way
        torch.testing.assert_close(s.batch.scores, adv.reshape(-1))
    other = value_targets(
        "td_lambda" if kind == "mc" else "mc", b.rewards, v, nv, b.terminated, b.truncated,
        GAMMA, LAM,
    )  # fmt: skip
    assert not torch.allclose(s.value_targets, other.reshape(-1))  # the two choices differ here


def _brute_no_vf(b, gamma):
    """R_t to the episode's end by an explicit sum, kept only where the episode ends in the
    batch; b(k) the mean of the kept R at within-episode step k; Â = R − b(k)."""
    T, N = b.rewards.shape
    done = (b.terminated | b.truncated).tolist()
    rows = []  # (t, n, R, k)
    for n in range(N):
        for t in range(T):
            end = next((u for u in range(t, T) if done[u][n]), None)
            if end is None:
                continue  # cut by the batch's end: no complete return
            R = sum(gamma ** (u - t) * float(b.rewards[u, n]) for u in range(t, end + 1))
            rows.append((t, n, R, int(b.timesteps[t, n])))
    by_k: dict[int, list[float]] = {}
    for _, _, R, k in rows:
        by_k.setdefault(k, []).append(R)
    rows.sort(key=lambda r: (r[0], r[1]))  # the update batch's order: time-major
    adv = [R - sum(by_k[k]) / len(by_k[k]) for _, _, R, k in rows]
    return [(t, n) for t, n, _, _ in rows], torch.tensor(adv, dtype=torch.float64)


def test_no_vf_scores_are_returns_minus_time_baseline_on_complete_episodes():
    src, pol = _source(baseline="time", steps=150)
    for i in range(2):
        s = src.collect(pol)
        b = src.sampler.last
        where, adv = _brute_no_vf(b, GAMMA)
        if i == 1:
            assert int(b.timesteps[0].max()) > 0  # an episode carried over from batch 1
        assert len(where) < b.num_steps  # some segment is cut by the batch end and left out
        torch.testing.assert_close(s.batch.scores.double(), adv, rtol=1e-5, atol=1e-5)
        obs = torch.stack([b.obs[t, n] for t, n in where])
        torch.testing.assert_close(s.batch.obs, obs)
        assert s.value_obs is None and s.value_targets is None


def test_complete_segments_marks_steps_up_to_the_last_episode_end():
    done = torch.tensor([[0, 1, 0], [1, 0, 0], [0, 0, 0], [1, 0, 1]], dtype=torch.bool)
    want = torch.tensor([[1, 1, 1], [1, 0, 1], [1, 0, 1], [1, 0, 1]], dtype=torch.bool)
    assert torch.equal(complete_segments(done), want)


def test_no_vf_without_any_episode_end_raises():
    src, pol = _source(baseline="time", steps=3, envs=1)
    with torch.no_grad():
        pol.log_std.fill_(-20.0)  # a still cart-pole: no episode ends in three steps
    with pytest.raises(ValueError, match="needs episodes that end within a batch"):
        src.collect(pol)


def test_no_vf_fits_nothing_through_the_trainer(tmp_path):
    res = optexp.train(
        out=str(tmp_path / "r"), baseline="time", iters=2, steps_per_iter=400, num_envs=4,
        progress=False,
    )  # fmt: skip
    ckpt = load_latest(tmp_path / "r")
    assert ckpt is not None
    assert "vf" not in ckpt.state["components"] and "fitter" not in ckpt.state["components"]
    assert all(math.isnan(r["vf_loss_before"]) for r in res.rows)  # no fit ran
    with_vf = optexp.train(
        out=str(tmp_path / "v"), iters=1, steps_per_iter=400, num_envs=4, progress=False
    )
    assert math.isfinite(with_vf.rows[0]["vf_loss_before"])


def test_bad_choices_are_one_line_errors():
    with pytest.raises(ConfigError, match="'nope': use one of value_function, time"):
        make_config({"baseline": "nope"})
    with pytest.raises(ConfigError, match="'td0': use one of td_lambda, monte_carlo"):
        make_config({"vf_target": "td0"})
    with pytest.raises(ConfigError, match=r"^--baseline 'time' has no effect with .*vine"):
        make_config({"baseline": "time", "sampling": "vine"})  # vine reads no baseline


def _layers(net):
    return [m.out_features for m in net.modules() if isinstance(m, torch.nn.Linear)]


@pytest.mark.parametrize("env", ["ThesisHumanoid-v0", "ThesisAnt-v0", "ThesisHumanoidStandup-v0"])
def test_thesis_3d_architecture(env):
    """Sec. 4.6.2: policy and value both tanh 100-50-25 with a linear output layer."""
    from optexp.run.build import build

    cfg = make_config({"env": env, "num_envs": 1, "steps_per_iter": 1000})
    c = build(cfg)
    try:
        act_dim = c.env.single_action_space.shape[0]
        assert _layers(c.algo.policy) == [100, 50, 25, act_dim]
        assert _layers(c.algo.vf) == [100, 50, 25, 1]
        acts = [type(m) for m in c.algo.vf.net]
        assert acts[1::2] == [torch.nn.Tanh] * 3 and acts[-1] is torch.nn.Linear
        assert (cfg.gamma, cfg.lam) == (0.995, 0.96)
    finally:
        c.env.close()


def test_thesis_cartpole_setup():
    """Sec. 4.6.2: linear policy, one 20-unit hidden layer for V, 20 × 1000-step trajectories."""
    from optexp.run.build import build

    cfg = make_config({"env": "cartpole"})
    c = build(cfg)
    assert _layers(c.algo.policy) == [1] and _layers(c.algo.vf) == [20, 1]
    assert (cfg.num_envs, cfg.steps_per_iter) == (20, 20_000)
    assert c.env.max_steps == 1000


def _source3(baseline, advantage="returns", steps=150, envs=3):
    torch.manual_seed(0)
    env = make_env("ContinuousCartPole-v0", envs, seed=3)
    vf = ValueFunction(4, hidden=(8,)) if baseline == "value_function" else None
    src = SinglePathGAE(
        sampler=_Spy(env=env, seed=1), vf=vf, steps=steps, gamma=GAMMA, lam=LAM,
        vf_target="monte_carlo", baseline=baseline, advantage=advantage,
    )  # fmt: skip
    return src, GaussianPolicy(obs_dim=4, act_dim=1, hidden=(), log_std=0.5)


def test_chapter3_returns_without_baseline_are_raw_discounted_sums():
    """Sec. 3.5.1: Q̂_t is the discounted sum of future rewards along the trajectory."""
    src, pol = _source3("none")
    for _ in range(2):
        s = src.collect(pol)
        b = src.sampler.last
        where, _ = _brute_no_vf(b, GAMMA)
        done = (b.terminated | b.truncated).tolist()
        want = []
        for t, n in where:
            end = next(u for u in range(t, b.rewards.shape[0]) if done[u][n])
            want.append(sum(GAMMA ** (u - t) * float(b.rewards[u, n]) for u in range(t, end + 1)))
        want_t = torch.tensor(want, dtype=torch.float64)
        torch.testing.assert_close(s.batch.scores.double(), want_t, rtol=1e-5, atol=1e-5)
        assert s.value_targets is None


def test_chapter3_returns_minus_value_function():
    """Algorithm 2: Â = Q̂ − V(s_t), Q̂ bootstrapped from V only where the batch cut the episode;
    V is fitted to the same Q̂ (Eq. 32); λ is not read."""
    src, pol = _source3("value_function")
    s = src.collect(pol)
    b, v, nv = _vf_inputs(src)
    q = value_targets("mc", b.rewards, v, nv, b.terminated, b.truncated, GAMMA, 0.0)
    torch.testing.assert_close(s.batch.scores, (q - v).reshape(-1))
    torch.testing.assert_close(s.value_targets, q.reshape(-1))
    lam_gae = gae(b.rewards, v, nv, b.terminated, b.truncated, GAMMA, LAM)
    assert not torch.allclose(s.batch.scores, lam_gae.reshape(-1))  # not GAE(γ, λ = 0.7)


def test_chapter3_time_baseline_matches_no_vf():
    a, pol = _source3("time")
    b, _ = _source3("time", advantage="gae")
    torch.testing.assert_close(a.collect(pol).batch.scores, b.collect(pol).batch.scores)


def test_advantage_choice_bad_input():
    with pytest.raises(ValueError, match="advantage 'gae' needs a value function"):
        _source3("none", advantage="gae")
    with pytest.raises(ValueError, match="advantage 'q' unknown"):
        _source3("none", advantage="q")
    with pytest.raises(ConfigError, match="--baseline none with --advantage gae"):
        make_config({"baseline": "none"})
    cfg = make_config({"baseline": "none", "advantage": "returns"})
    assert (cfg.baseline, cfg.advantage) == ("none", "returns")


def test_chapter3_estimator_through_the_trainer(tmp_path):
    res = optexp.train(
        out=str(tmp_path / "r"), advantage="returns", baseline="none", iters=2,
        steps_per_iter=400, num_envs=4, progress=False,
    )  # fmt: skip
    ckpt = load_latest(tmp_path / "r")
    assert ckpt is not None and "vf" not in ckpt.state["components"]
    assert all(math.isnan(r["vf_loss_before"]) for r in res.rows)
