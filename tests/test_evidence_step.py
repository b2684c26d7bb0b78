"""TRPO's step at the maximum return (issue #24): δ shrinks with the advantages' spread.

At InvertedPendulum-v5's cap every episode is cut by the time limit with the same return; the
advantages are only the value function's residual error (std ≈ 0.003 of the return's running
std against 0.2-0.6 while learning), yet the scale-free trust-region step spent the whole δ each
iteration and the policy random-walked off the maximum. ``adv_scale_floor`` κ shrinks δ to
δ·min(1, (a/κ)²), a = std(Â) / the discounted return's running std.
"""

import math

import numpy as np
import pytest
import torch

import optexp
from optexp.algos.problem import PolicyGradientProblem
from optexp.algos.steps import TrustRegionRule, evidence_kl_limit
from optexp.core.normalization import RunningNormalizer
from optexp.data import UpdateBatch
from optexp.envs.make import make_env
from optexp.models.policies import GaussianPolicy
from optexp.sampling.single_path import SinglePathSampler

D = 0.01


def test_kl_limit_formula():
    assert evidence_kl_limit(D, 0.01, 0.02) == pytest.approx(D / 4, rel=1e-12)
    assert evidence_kl_limit(D, 0.002, 0.02) == pytest.approx(D / 100, rel=1e-12)
    assert evidence_kl_limit(D, 0.02, 0.02) == D  # continuous at a = κ
    assert evidence_kl_limit(D, 0.5, 0.02) == D
    assert evidence_kl_limit(D, None, 0.02) == D  # scale unknown (vine): δ
    assert evidence_kl_limit(D, 0.001, 0.0) == D  # off
    assert evidence_kl_limit(D, math.nan, 0.02) == D


def _problem(spread: float, scale: float | None, seed: int = 0) -> PolicyGradientProblem:
    torch.manual_seed(seed)
    pol = GaussianPolicy(obs_dim=3, act_dim=2, hidden=(), log_std=-0.5).double()
    pol.log_std.requires_grad_(False)  # the KL is then exactly quadratic in θ
    g = torch.Generator().manual_seed(seed + 1)
    obs = torch.randn(256, 3, generator=g, dtype=torch.float64)
    with torch.no_grad():
        a = pol(obs).sample(g)
    z = torch.randn(256, generator=g, dtype=torch.float64)
    scores = spread * (z - z.mean()) / z.std()  # std exactly ``spread``
    batch = UpdateBatch(obs=obs, actions=a, scores=scores, score_scale=scale)
    return PolicyGradientProblem(policy=pol, batch=batch, damping=0.0)


@pytest.mark.parametrize("spread,expected", [(0.5, D), (0.01, D / 4), (0.004, D / 25)])
def test_step_spends_the_shrunk_trust_region(spread, expected):
    """A linear Gaussian policy with frozen σ: the KL is quadratic, so CG's full step lands on
    the boundary δ' exactly, with the scores standardized or not."""
    for scale in (1.0, 40.0):
        prob = _problem(spread * scale, scale)
        assert prob.advantage_scale() == pytest.approx(spread, rel=1e-12)
        st = TrustRegionRule(max_kl=D, cg_iters=20, adv_scale_floor=0.02).step(prob)
        assert st.kl_limit == pytest.approx(expected, rel=1e-12)
        assert st.step_accepted == 1.0 and st.step_fraction == 1.0
        assert st.kl == pytest.approx(expected, rel=1e-6)


def test_without_a_scale_or_floor_the_step_is_scale_free():
    for prob, floor in ((_problem(0.004, None), 0.02), (_problem(0.004, 1.0), 0.0)):
        st = TrustRegionRule(max_kl=D, cg_iters=20, adv_scale_floor=floor).step(prob)
        assert st.kl_limit == D and st.kl == pytest.approx(D, rel=1e-6)


def test_constant_scores_take_no_step():
    """a = 0 (every Â equal, e.g. the time baseline with one trajectory per timestep): δ' = 0,
    the policy stays exactly at θ_old, also with unstandardized scores (where g ≠ 0)."""
    prob = _problem(1.0, 1.0)
    b = prob.batch
    const = UpdateBatch(obs=b.obs, actions=b.actions, scores=torch.full_like(b.scores, 3.0),
                        score_scale=1.0)  # fmt: skip
    prob = PolicyGradientProblem(policy=prob.policy, batch=const, normalize_scores=False)
    before = [p.detach().clone() for p in prob.params]
    st = TrustRegionRule(max_kl=D, adv_scale_floor=0.02).step(prob)
    assert st.kl_limit == 0.0 and st.step_accepted == 0.0 and st.kl == 0.0
    assert all(torch.equal(p, q) for p, q in zip(prob.params, before, strict=True))


@pytest.mark.parametrize("normalize", [False, True])
def test_sampler_tracks_the_return_scale(normalize):
    """return_scale is the running std of Σ γ^k r_t (reset at episode ends) over every step
    seen, in the units of the rewards handed out (1 when they are divided by it)."""
    gamma = 0.9
    env = make_env("optexp_test_envs:optexp_test_envs/Drift-v0", 3, seed=0)
    sp = SinglePathSampler(
        env=env,
        seed=0,
        reward_scale_gamma=gamma if normalize else None,
        return_gamma=None if normalize else gamma,
    )
    pol = GaussianPolicy(obs_dim=2, act_dim=1, hidden=())
    assert sp.return_scale is None
    b = sp.collect(pol, 3 * 120)  # 2.4 episodes per env: resets inside the batch
    if normalize:
        assert sp.return_scale == 1.0
        return
    r, done = b.rewards.double().numpy(), (b.terminated | b.truncated).numpy()
    run, seen = np.zeros(3), RunningNormalizer(1)
    for t in range(r.shape[0]):
        run = run * gamma + r[t]
        seen.update(run[:, None])
        run[done[t]] = 0.0
    assert sp.return_scale == pytest.approx(float(np.sqrt(seen.var[0])), rel=1e-5)
    assert sp.return_scale > 0.1


SMALL = dict(
    steps_per_iter=400,
    num_envs=4,
    policy_hidden=(8,),
    vf_hidden=(8,),
    vf_fit="adam",
    vf_iters=20,
    vf_lr=1e-2,
    gamma=0.9,
    progress=False,
    seed=3,
)


@pytest.mark.parametrize("floor", [0.02, 0.0])
def test_a_batch_without_information_barely_moves_the_policy(tmp_path, floor):
    """At the maximum (AtMax: every episode cut at 50 steps with return 50) the fix keeps the
    KL per iteration far below δ; without it (floor 0) TRPO spends ≈ δ on the value function's
    residual error every iteration."""
    res = optexp.train(
        env="optexp_test_envs:optexp_test_envs/AtMax-v0",
        out=str(tmp_path / f"f{floor}"),
        iters=8,
        adv_scale_floor=floor,
        **SMALL,
    )
    later = res.rows[5:]  # V has learned the constant 1/(1−γ) by then (its loss < 0.01)
    assert all(r["vf_loss_before"] < 0.01 for r in later)
    kl = np.array([r["kl"] for r in later])
    assert all(r["return_mean"] == 50.0 for r in res.rows)
    if floor:
        assert (kl < D / 20).all(), kl
        assert all(r["kl_limit"] < D / 20 for r in later)
    else:
        assert (kl > D / 2).all(), kl
        assert all(r["kl_limit"] == D for r in later)
