"""GAE and returns against brute force: the weighted sum of k-step estimators (Eq. 26)."""

import pytest
import torch

from optexp.advantages import discounted_returns, gae, time_baseline


def _case(seed, T=9, N=3):
    g = torch.Generator().manual_seed(seed)
    r = torch.randn(T, N, generator=g, dtype=torch.float64)
    v = torch.randn(T, N, generator=g, dtype=torch.float64)
    nv = torch.randn(T, N, generator=g, dtype=torch.float64)
    term = torch.zeros(T, N, dtype=torch.bool)
    trunc = torch.zeros(T, N, dtype=torch.bool)
    term[2, 0] = True
    trunc[5, 0] = True
    trunc[3, 1] = True
    term[7, 1] = True
    # env 2 runs through the whole batch (bootstrap at T-1)
    for t in range(T - 1):  # within an episode, next_values[t] = values[t+1]
        cont = ~(term[t] | trunc[t])
        nv[t, cont] = v[t + 1, cont]
    return r, v, nv, term, trunc


def _brute_force_gae(r, v, nv, term, trunc, gamma, lam):
    T, N = r.shape
    out = torch.zeros(T, N, dtype=torch.float64)
    for n in range(N):
        for t in range(T):
            # K: steps until this episode's segment ends (end included)
            K = 1
            while not (term[t + K - 1, n] or trunc[t + K - 1, n]) and t + K < T:
                K += 1

            def k_step(k, t=t, n=n):  # Â^(k): k rewards then γ^k V at the k-th next state
                ret = sum(gamma**i * r[t + i, n] for i in range(k))
                last = t + k - 1
                boot = 0.0 if term[last, n] else nv[last, n]
                return -v[t, n] + ret + gamma**k * boot

            # (1−λ)(Â(1) + λÂ(2) + ...) with Â(k) = Â(K) for k ≥ K (the episode has ended)
            est = sum((1 - lam) * lam ** (k - 1) * k_step(k) for k in range(1, K))
            est = est + lam ** (K - 1) * k_step(K)
            out[t, n] = est
    return out


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.9, 0.0), (0.97, 1.0), (1.0, 0.5)])
def test_gae_matches_weighted_k_step_sum(gamma, lam):
    r, v, nv, term, trunc = _case(0)
    torch.testing.assert_close(
        gae(r, v, nv, term, trunc, gamma, lam), _brute_force_gae(r, v, nv, term, trunc, gamma, lam)
    )


def test_gae_special_cases():
    r, v, nv, term, trunc = _case(1)
    # λ = 0: the TD residual (Eq. 27)
    delta = r + 0.9 * nv * (~term) - v
    torch.testing.assert_close(gae(r, v, nv, term, trunc, 0.9, 0.0), delta)
    # λ = 1: discounted returns minus V (Eq. 28)
    torch.testing.assert_close(
        gae(r, v, nv, term, trunc, 0.9, 1.0), discounted_returns(r, nv, term, trunc, 0.9) - v
    )


def test_termination_and_truncation_differ():
    r = torch.ones(1, 1, dtype=torch.float64)
    v = torch.zeros(1, 1, dtype=torch.float64)
    nv = torch.full((1, 1), 10.0, dtype=torch.float64)
    yes = torch.ones(1, 1, dtype=torch.bool)
    no = torch.zeros(1, 1, dtype=torch.bool)
    assert float(gae(r, v, nv, yes, no, 0.5, 0.9)) == 1.0  # V(terminal) = 0
    assert float(gae(r, v, nv, no, yes, 0.5, 0.9)) == 6.0  # bootstrap 1 + 0.5·10


def test_discounted_returns_brute_force():
    r, _, nv, term, trunc = _case(2)
    T, N = r.shape
    out = discounted_returns(r, nv, term, trunc, 0.95)
    for n in range(N):
        for t in range(T):
            total, k = 0.0, 0
            while True:
                total += 0.95**k * r[t + k, n]
                if term[t + k, n]:
                    break
                if trunc[t + k, n] or t + k == T - 1:
                    total += 0.95 ** (k + 1) * nv[t + k, n]
                    break
                k += 1
            assert float(out[t, n]) == pytest.approx(float(total), rel=1e-12)


def test_time_baseline_averages_per_timestep():
    returns = torch.tensor([[1.0, 3.0], [5.0, 7.0]])
    steps = torch.tensor([[0, 0], [1, 0]])
    torch.testing.assert_close(
        time_baseline(returns, steps), torch.tensor([[11 / 3, 11 / 3], [5.0, 11 / 3]])
    )
