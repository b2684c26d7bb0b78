"""Property-based tests (hypothesis): GAE and returns on random episode layouts against brute
force, CG on random SPD systems against a direct solve, KL ≥ 0 and KL(p‖p) = 0."""

from __future__ import annotations

import numpy as np
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from optexp.core.advantages import discounted_returns, gae
from optexp.core.distributions import Categorical, DiagGaussian, FactoredCategorical
from optexp.core.optim.conjugate_gradient import conjugate_gradient

SETTINGS = settings(max_examples=60, deadline=None)


@st.composite
def layouts(draw):
    """A random ``[T, N]`` batch: rewards, values, and episode ends (terminal or truncated)."""
    T = draw(st.integers(1, 12))
    N = draw(st.integers(1, 3))
    seed = draw(st.integers(0, 2**31 - 1))
    g = np.random.default_rng(seed)
    ends = g.random((T, N)) < draw(st.floats(0.0, 0.6))
    term = ends & (g.random((T, N)) < 0.5)
    trunc = ends & ~term
    f = lambda: torch.from_numpy(g.normal(size=(T, N)))
    gamma = draw(st.floats(0.0, 1.0))
    lam = draw(st.floats(0.0, 1.0))
    return f(), f(), f(), torch.from_numpy(term), torch.from_numpy(trunc), gamma, lam


def _brute_gae(r, v, nv, term, trunc, gamma, lam):
    """Â_t = Σ_l (γλ)^l δ_{t+l} (Eq. 26) summed explicitly to the episode's end or the batch's."""
    T, N = r.shape
    out = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            total, k = 0.0, t
            while k < T:
                boot = 0.0 if term[k, n] else gamma * nv[k, n]
                delta = r[k, n] + boot - v[k, n]  # δ_k, V(s_{k+1}) = 0 at termination
                total += (gamma * lam) ** (k - t) * delta
                if term[k, n] or trunc[k, n]:
                    break
                k += 1
            out[t, n] = total
    return out


def _brute_returns(r, nv, term, trunc, gamma):
    """Σ_l γ^l r_{t+l} to the episode's end, + γ^(L+1) V(s_end) unless terminal (Eq. 32)."""
    T, N = r.shape
    out = np.zeros((T, N))
    for n in range(N):
        for t in range(T):
            total, k = 0.0, t
            while True:
                total += gamma ** (k - t) * r[k, n]
                if term[k, n]:
                    break
                if trunc[k, n] or k == T - 1:
                    total += gamma ** (k - t + 1) * nv[k, n]
                    break
                k += 1
            out[t, n] = total
    return out


@SETTINGS
@given(layouts())
def test_gae_matches_brute_force(b):
    r, v, nv, term, trunc, gamma, lam = b
    got = gae(r, v, nv, term, trunc, gamma, lam).numpy()
    want = _brute_gae(r.numpy(), v.numpy(), nv.numpy(), term.numpy(), trunc.numpy(), gamma, lam)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


@SETTINGS
@given(layouts())
def test_discounted_returns_match_brute_force(b):
    r, _, nv, term, trunc, gamma, _ = b
    got = discounted_returns(r, nv, term, trunc, gamma).numpy()
    want = _brute_returns(r.numpy(), nv.numpy(), term.numpy(), trunc.numpy(), gamma)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)


@SETTINGS
@given(layouts())
def test_gae_lambda_one_is_returns_minus_values(b):
    """GAE(γ, 1) = V̂ − V (Eq. 26 with λ = 1 telescopes) when V(s_{t+1}) is the next row's V."""
    r, v, nv, term, trunc, gamma, _ = b
    nv = nv.clone()
    inside = ~(term | trunc)[:-1]
    nv[:-1][inside] = v[1:][inside]  # within an episode, s_{t+1} is the next step's state
    got = gae(r, v, nv, term, trunc, gamma, 1.0)
    np.testing.assert_allclose(
        got.numpy(), (discounted_returns(r, nv, term, trunc, gamma) - v).numpy(), atol=1e-9
    )


@SETTINGS
@given(st.integers(1, 8), st.integers(0, 2**31 - 1))
def test_cg_solves_random_spd_systems(n, seed):
    """n CG iterations solve an n×n SPD system (exact in exact arithmetic; cond(A) ≤ 1 + 9n)."""
    g = np.random.default_rng(seed)
    M = g.uniform(-1, 1, (n, n))
    A = torch.from_numpy(M @ M.T + np.eye(n))
    b = torch.from_numpy(g.normal(size=n))
    res = conjugate_gradient(lambda p: A @ p, b, iters=n, residual_tol=1e-30)
    want = np.linalg.solve(A.numpy(), b.numpy())
    np.testing.assert_allclose(res.x.numpy(), want, rtol=1e-7, atol=1e-9)
    assert abs(res.xAx - float(res.x @ A @ res.x)) <= 1e-8 * max(1.0, abs(res.xAx))


finite = st.floats(-5.0, 5.0, allow_nan=False)


@st.composite
def gaussians(draw):
    B, d = draw(st.integers(1, 4)), draw(st.integers(1, 3))
    arr = lambda: torch.tensor(draw(st.lists(finite, min_size=B * d, max_size=B * d))).view(B, d)
    return DiagGaussian(arr(), arr().clamp(-3, 3)), DiagGaussian(arr(), arr().clamp(-3, 3))


@st.composite
def categoricals(draw):
    B, K = draw(st.integers(1, 4)), draw(st.integers(2, 5))
    arr = lambda: torch.tensor(draw(st.lists(finite, min_size=B * K, max_size=B * K))).view(B, K)
    return Categorical(arr()), Categorical(arr())


@st.composite
def factored(draw):
    B = draw(st.integers(1, 3))
    sizes = tuple(draw(st.lists(st.integers(2, 4), min_size=1, max_size=3)))
    m = sum(sizes)
    arr = lambda: torch.tensor(draw(st.lists(finite, min_size=B * m, max_size=B * m))).view(B, m)
    return FactoredCategorical(arr(), sizes), FactoredCategorical(arr(), sizes)


@SETTINGS
@given(st.one_of(gaussians(), categoricals(), factored()))
def test_kl_nonnegative_and_zero_on_itself(pq):
    p, q = pq
    kl = p.kl(q)
    assert kl.shape == (p.params[0].shape[0],)
    assert (kl >= -1e-5).all(), kl  # float32 rounding only
    assert p.kl(p).abs().max() <= 1e-6
