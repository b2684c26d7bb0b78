"""Algorithm 3 and Eq. (11) on random finite MDPs, exactly (thesis sec. 3.2-3.3)."""

import numpy as np
import pytest

from optexp.core.theory import (
    FiniteMDP,
    approximate_policy_iteration,
    evaluate,
    kl_max,
    penalty,
    surrogate,
)


def _random_policy(S, A, rng, temp=1.0):
    z = rng.normal(size=(S, A)) * temp
    p = np.exp(z - z.max(1, keepdims=True))
    return p / p.sum(1, keepdims=True)


def _rollout_eta(mdp, pi, rng, episodes=20000, horizon=200):
    """Monte Carlo η = E[Σ γ^t r_t], an independent check of the linear solve."""
    S, _A = mdp.R.shape
    s = rng.choice(S, size=episodes, p=mdp.rho0)
    total = np.zeros(episodes)
    disc = 1.0
    for _ in range(horizon):
        a = (pi[s].cumsum(1) > rng.random((episodes, 1))).argmax(1)
        total += disc * mdp.R[s, a]
        u = rng.random((episodes, 1))
        s = (mdp.P[s, a].cumsum(1) > u).argmax(1)
        disc *= mdp.gamma
    return total.mean(), total.std() / np.sqrt(episodes)


def test_exact_eta_matches_monte_carlo():
    mdp = FiniteMDP.random(5, 3, 0.9, seed=0)
    rng = np.random.default_rng(1)
    pi = _random_policy(5, 3, rng)
    mc, se = _rollout_eta(mdp, pi, rng)
    assert abs(evaluate(mdp, pi).eta - mc) < 4 * se


def test_surrogate_matches_eta_to_first_order():
    """Eq. (6): L_π(π) = η(π) and ∇L = ∇η at π (central differences along a logit direction)."""
    mdp = FiniteMDP.random(4, 3, 0.8, seed=2)
    rng = np.random.default_rng(3)
    z = rng.normal(size=(4, 3))
    dz = rng.normal(size=(4, 3))
    soft = lambda x: np.exp(x) / np.exp(x).sum(1, keepdims=True)
    ev = evaluate(mdp, soft(z))
    assert surrogate(ev, soft(z)) == pytest.approx(ev.eta, abs=1e-12)
    h = 1e-5
    d_eta = (evaluate(mdp, soft(z + h * dz)).eta - evaluate(mdp, soft(z - h * dz)).eta) / (2 * h)
    d_L = (surrogate(ev, soft(z + h * dz)) - surrogate(ev, soft(z - h * dz))) / (2 * h)
    assert d_L == pytest.approx(d_eta, rel=1e-6)


@pytest.mark.parametrize("seed", range(4))
def test_eq11_bound_holds_for_arbitrary_policies(seed):
    """η(π̃) ≥ L_π(π̃) − C D_KL^max(π, π̃) with C = 2εγ/(1−γ)², ε = max |A_π|, for random π̃
    near and far from π. (The theorem's C is loose: these MDPs satisfy the bound even with C/10,
    so this checks the bound and the exact quantities, not that C is the smallest valid one.)"""
    rng = np.random.default_rng(seed)
    mdp = FiniteMDP.random(6, 3, 0.7, seed=10 + seed)
    pi = _random_policy(6, 3, rng)
    ev = evaluate(mdp, pi)
    C = penalty(mdp, float(np.abs(ev.A).max()))
    for temp in (0.01, 0.1, 1.0, 3.0):
        for _ in range(10):
            z = np.log(pi) + temp * rng.normal(size=pi.shape)
            new = np.exp(z) / np.exp(z).sum(1, keepdims=True)
            rhs = surrogate(ev, new) - C * kl_max(pi, new)
            assert evaluate(mdp, new).eta >= rhs - 1e-10, (temp, rhs)


@pytest.mark.parametrize("seed", range(3))
def test_algorithm3_never_decreases_eta_and_respects_the_bound(seed):
    mdp = FiniteMDP.random(5, 3, 0.6, seed=seed)
    pi0 = _random_policy(5, 3, np.random.default_rng(seed))
    _pi, log = approximate_policy_iteration(mdp, pi0, iters=8)
    assert all(b >= a - 1e-10 for a, b in zip(log.eta, log.eta[1:], strict=False))
    assert log.eta[-1] > log.eta[0] + 1e-6  # it makes progress
    assert max(log.kl) > 0
    # each step is the penalized maximizer: it beats π_i itself and small perturbations of it
    ev = evaluate(mdp, pi0)
    C = penalty(mdp, float(np.abs(ev.A).max()))
    from optexp.core.theory import maximize_penalized

    best = maximize_penalized(ev, pi0, C)
    m = lambda q: surrogate(ev, q) - C * kl_max(pi0, q)
    rng = np.random.default_rng(seed)
    for _ in range(20):
        z = np.log(best) + 0.05 * rng.normal(size=best.shape)
        q = np.exp(z) / np.exp(z).sum(1, keepdims=True)
        assert m(best) >= m(q) - 1e-9


# The checker must catch a broken step: each test below breaks one guarantee of Algorithm 3 and
# expects the matching BoundViolationError (deleting that check in theory.py makes it fail).


@pytest.mark.parametrize("seed", [0, 3, 4, 5])
def test_algorithm3_checker_catches_a_zero_penalty(seed, monkeypatch):
    """With C = 0 the step maximizes L alone (a policy-iteration step): η still rises, but L
    overestimates it and Eq. (11)'s bound η ≥ L − C·D_KL^max = L fails at some iteration."""
    import optexp.core.theory as th
    from optexp.core.theory import BoundViolationError

    monkeypatch.setattr(th, "penalty", lambda mdp, eps: 0.0)
    mdp = FiniteMDP.random(5, 3, 0.6, seed=seed)
    pi0 = _random_policy(5, 3, np.random.default_rng(seed))
    with pytest.raises(BoundViolationError, match=r"η = .* < bound"):
        approximate_policy_iteration(mdp, pi0, iters=8)


@pytest.mark.parametrize("seed", range(3))
def test_algorithm3_checker_catches_an_update_that_lowers_eta(seed, monkeypatch):
    """An update toward the worst actions (π̃ ∝ π·exp(−A)) lowers η while the bound with the
    true C stays below it, so it is the monotonic-improvement check that must fire."""
    import optexp.core.theory as th
    from optexp.core.theory import BoundViolationError

    def worse(ev, pi, C):
        q = pi * np.exp(-ev.A)  # the opposite of an improvement step
        return q / q.sum(1, keepdims=True)

    monkeypatch.setattr(th, "maximize_penalized", worse)
    mdp = FiniteMDP.random(5, 3, 0.6, seed=seed)
    pi0 = _random_policy(5, 3, np.random.default_rng(seed))
    with pytest.raises(BoundViolationError, match="η fell"):
        approximate_policy_iteration(mdp, pi0, iters=8)


# Mutants: C = 2εγ/(1−γ) (a power of (1 − γ) dropped); D_KL^max with its arguments swapped.
def test_penalty_and_kl_max_closed_forms():
    """C = 2εγ/(1−γ)² (Eq. 11) and D_KL^max(π, π̃) = max_s Σ_a π log(π/π̃), KL(π ‖ π̃) in that
    order (the bound of Eq. 11 is in KL(π_old ‖ π_new))."""
    mdp = FiniteMDP.random(3, 2, 0.9, seed=0)
    assert penalty(mdp, 0.5) == pytest.approx(2 * 0.5 * 0.9 / 0.1**2, rel=1e-14)
    pi = np.array([[0.5, 0.5], [0.9, 0.1], [0.2, 0.8]])
    new = np.array([[0.99, 0.01], [0.6, 0.4], [0.25, 0.75]])
    kl = (pi * np.log(pi / new)).sum(1)
    reverse = (new * np.log(new / pi)).sum(1)
    assert abs(kl.max() - reverse.max()) > 0.3  # the order matters here
    assert kl_max(pi, new) == pytest.approx(kl.max(), rel=1e-12)


# Mutant: Algorithm 3's ε' = max A instead of max |A| (a smaller, invalid penalty).
@pytest.mark.parametrize("seed", [3, 4])
def test_algorithm3_step_and_bound_use_epsilon_max_abs_advantage(seed):
    """One iteration: π_1 = argmax L − C·D_KL^max with C = 2ε'γ/(1−γ)², ε' = max_{s,a} |A|,
    and the logged bound is L_π0(π_1) − C·D_KL^max(π_0, π_1)."""
    from optexp.core.theory import maximize_penalized

    mdp = FiniteMDP.random(5, 3, 0.6, seed=seed)
    pi0 = _random_policy(5, 3, np.random.default_rng(seed))
    ev = evaluate(mdp, pi0)
    eps = float(np.abs(ev.A).max())
    assert eps > float(ev.A.max()) * 1.2  # the sign of A matters for these MDPs
    C = 2 * eps * mdp.gamma / (1 - mdp.gamma) ** 2
    pi1, log = approximate_policy_iteration(mdp, pi0, iters=1)
    np.testing.assert_allclose(pi1, maximize_penalized(ev, pi0, C), rtol=0, atol=1e-12)
    assert log.bound[0] == pytest.approx(surrogate(ev, pi1) - C * kl_max(pi0, pi1), abs=1e-12)
    assert log.eta == pytest.approx([ev.eta, evaluate(mdp, pi1).eta], abs=1e-12)
    assert log.kl[0] > 1e-6
