"""GAE and returns against brute force: the weighted sum of k-step estimators (Eq. 26)."""

import re

import pytest
import torch

from optexp.core.advantages import (
    discounted_returns,
    episode_timesteps,
    gae,
    td_lambda_returns,
    time_baseline,
    time_dependent_baseline,
    value_targets,
)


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


# ---- ragged layouts: Monte Carlo and TD(λ) targets, the "No VF" baseline (sec. 4.5-4.6) ----


def _ragged(seed, T=13, N=6, p_end=0.25):
    """Random rewards and values; episode ends at random, each a termination or a truncation."""
    g = torch.Generator().manual_seed(seed)
    r = torch.randn(T, N, generator=g, dtype=torch.float64)
    v = torch.randn(T, N, generator=g, dtype=torch.float64)
    nv = torch.randn(T, N, generator=g, dtype=torch.float64)
    ends = torch.rand(T, N, generator=g) < p_end
    kind = torch.rand(T, N, generator=g) < 0.5
    term, trunc = ends & kind, ends & ~kind
    for t in range(T - 1):
        cont = ~ends[t]
        nv[t, cont] = v[t + 1, cont]
    start = torch.randint(0, 7, (N,), generator=g)  # episodes carried over from a past batch
    return r, v, nv, term, trunc, start


def _segment(term, trunc, t, n):
    """Steps from t to the end of its episode's segment in the batch (end included)."""
    T = term.shape[0]
    k = 1
    while not (term[t + k - 1, n] or trunc[t + k - 1, n]) and t + k < T:
        k += 1
    return k


def _boot(nv, term, last, n):
    return 0.0 if term[last, n] else float(nv[last, n])


@pytest.mark.parametrize("seed", range(8))
def test_monte_carlo_targets_on_ragged_batches(seed):
    r, v, nv, term, trunc, _ = _ragged(seed)
    gamma = 0.93
    out = value_targets("mc", r, v, nv, term, trunc, gamma, 0.5)
    T, N = r.shape
    for n in range(N):
        for t in range(T):
            K = _segment(term, trunc, t, n)
            # Eq. (32): Σ γ^l r_{t+l}, + γ^K V(s_{t+K}) only where the episode was cut
            want = sum(gamma**i * float(r[t + i, n]) for i in range(K))
            want += gamma**K * _boot(nv, term, t + K - 1, n)
            assert float(out[t, n]) == pytest.approx(want, rel=1e-12, abs=1e-12)
    assert not (term & trunc).any() and term.any() and trunc.any()


def _lambda_return(r, nv, term, trunc, t, n, gamma, lam):
    """(1 − λ) Σ_k λ^(k−1) G^(k) with G^(k) = G^(K) past the segment's end (K steps)."""
    K = _segment(term, trunc, t, n)

    def g(k):  # k-step return: k rewards, then γ^k V(s_{t+k})
        last = t + k - 1
        boot = _boot(nv, term, last, n) if k == K else float(nv[last, n])
        return sum(gamma**i * float(r[t + i, n]) for i in range(k)) + gamma**k * boot

    return sum((1 - lam) * lam ** (k - 1) * g(k) for k in range(1, K)) + lam ** (K - 1) * g(K)


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("gamma,lam", [(0.95, 0.8), (0.99, 0.0), (0.9, 1.0), (1.0, 0.6)])
def test_td_lambda_targets_are_lambda_returns(seed, gamma, lam):
    r, v, nv, term, trunc, _ = _ragged(seed)
    out = value_targets("td_lambda", r, v, nv, term, trunc, gamma, lam)
    torch.testing.assert_close(out, td_lambda_returns(r, v, nv, term, trunc, gamma, lam))
    T, N = r.shape
    for n in range(N):
        for t in range(T):
            want = _lambda_return(r, nv, term, trunc, t, n, gamma, lam)
            assert float(out[t, n]) == pytest.approx(want, rel=1e-10, abs=1e-10)


def test_td_lambda_one_is_monte_carlo():
    r, v, nv, term, trunc, _ = _ragged(11)
    torch.testing.assert_close(
        value_targets("td_lambda", r, v, nv, term, trunc, 0.97, 1.0),
        value_targets("mc", r, v, nv, term, trunc, 0.97, 0.3),
    )


@pytest.mark.parametrize("seed", range(8))
def test_episode_timesteps_count_within_episodes(seed):
    _, _, _, term, trunc, start = _ragged(seed)
    k = episode_timesteps(term, trunc, start)
    T, N = term.shape
    for n in range(N):
        c = int(start[n])
        for t in range(T):
            assert int(k[t, n]) == c
            c = 0 if (term[t, n] or trunc[t, n]) else c + 1


@pytest.mark.parametrize("bootstrap", [False, True])
@pytest.mark.parametrize("seed", range(8))
def test_no_vf_baseline_on_ragged_batches(seed, bootstrap):
    """Sec. 4.6.3: the return at each timestep index, averaged over the batch's trajectories."""
    r, _, nv, term, trunc, start = _ragged(seed, T=17, N=7)
    gamma = 0.9
    steps = episode_timesteps(term, trunc, start)
    returns, base = time_dependent_baseline(
        r, term, trunc, steps, gamma, next_values=nv if bootstrap else None
    )
    T, N = r.shape
    # brute force: list every trajectory (segment) of the batch, its start index and returns
    by_index: dict[int, list[float]] = {}
    sample_return = {}
    for n in range(N):
        t, k0 = 0, int(start[n])
        while t < T:
            K = _segment(term, trunc, t, n)
            for i in range(K):  # the returns of this trajectory's samples
                G = sum(gamma**j * float(r[t + i + j, n]) for j in range(K - i))
                if bootstrap:
                    G += gamma ** (K - i) * _boot(nv, term, t + K - 1, n)
                sample_return[(t + i, n)] = G
                by_index.setdefault(k0 + i, []).append(G)
            t, k0 = t + K, 0
    for (t, n), G in sample_return.items():
        assert float(returns[t, n]) == pytest.approx(G, rel=1e-12, abs=1e-12)
        mean = sum(by_index[int(steps[t, n])]) / len(by_index[int(steps[t, n])])
        assert float(base[t, n]) == pytest.approx(mean, rel=1e-12, abs=1e-12)
    assert max(len(v) for v in by_index.values()) >= 3  # indices shared by several trajectories


def test_no_vf_baseline_checks_timesteps_against_flags():
    r, _, _, term, trunc, start = _ragged(3)
    steps = episode_timesteps(term, trunc, start)
    bad = steps.clone()
    t, n = [int(i) for i in (term | trunc)[:-1].nonzero()[0]]
    bad[t + 1, n] += 1  # should restart at 0 after the episode end at [t, n]
    with pytest.raises(ValueError, match=rf"timesteps disagree .* \[{t + 1}, {n}\]"):
        time_dependent_baseline(r, term, trunc, bad, 0.9)
    with pytest.raises(ValueError, match="integer tensor"):
        time_dependent_baseline(r, term, trunc, steps.double(), 0.9)


def test_bad_inputs_raise_one_line_errors():
    r, v, nv, term, trunc, _ = _ragged(0)
    with pytest.raises(ValueError, match=r"values has shape \(12, 6\), expected \(13, 6\)"):
        gae(r, v[:-1], nv, term, trunc, 0.9, 0.9)
    with pytest.raises(ValueError, match=re.escape("rewards must be a [T, N] tensor, got (13,)")):
        discounted_returns(r[:, 0], nv[:, 0], term[:, 0], trunc[:, 0], 0.9)
    with pytest.raises(ValueError, match="terminated must be a bool tensor"):
        gae(r, v, nv, term.double(), trunc, 0.9, 0.9)
    with pytest.raises(ValueError, match=re.escape("lam must lie in [0, 1], got 1.5")):
        td_lambda_returns(r, v, nv, term, trunc, 0.9, 1.5)
    with pytest.raises(ValueError, match=re.escape("gamma must lie in [0, 1], got -0.1")):
        discounted_returns(r, nv, term, trunc, -0.1)
    with pytest.raises(ValueError, match="value target 'td' unknown: use one of mc, td_lambda"):
        value_targets("td", r, v, nv, term, trunc, 0.9, 0.9)
    with pytest.raises(ValueError, match="start must be"):
        episode_timesteps(term, trunc, torch.tensor([1, 2]))


# ---- chapter 3's single-path estimator: Q̂ along the trajectory minus a baseline (sec. 3.5.1) ----


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("baseline", ["none", "time", "value_function"])
def test_return_advantages_against_enumerated_sums(seed, baseline):
    from optexp.core.advantages import return_advantages

    r, v, nv, term, trunc, start = _ragged(seed, T=15, N=5)
    gamma = 0.92
    steps = episode_timesteps(term, trunc, start)
    returns = discounted_returns(r, nv, term, trunc, gamma)
    adv = return_advantages(baseline, returns, values=v, timesteps=steps)
    T, N = r.shape
    q = {}  # Q̂ by an explicit sum to the segment's end, bootstrapped only where cut
    for n in range(N):
        for t in range(T):
            K = _segment(term, trunc, t, n)
            q[(t, n)] = sum(gamma**i * float(r[t + i, n]) for i in range(K))
            q[(t, n)] += gamma**K * _boot(nv, term, t + K - 1, n)
    for (t, n), Q in q.items():
        if baseline == "none":
            want = Q
        elif baseline == "value_function":
            want = Q - float(v[t, n])
        else:
            same = [q[k] for k in q if int(steps[k]) == int(steps[t, n])]
            want = Q - sum(same) / len(same)
        assert float(adv[t, n]) == pytest.approx(want, rel=1e-12, abs=1e-12)


def test_returns_minus_value_is_gae_at_lambda_one():
    """Algorithm 2's Q̂ − V with Q̂ bootstrapped at cuts equals GAE(γ, 1) (Eq. 26)."""
    from optexp.core.advantages import return_advantages

    r, v, nv, term, trunc, _ = _ragged(4)
    returns = discounted_returns(r, nv, term, trunc, 0.95)
    torch.testing.assert_close(
        return_advantages("value_function", returns, values=v),
        gae(r, v, nv, term, trunc, 0.95, 1.0),
    )


def test_return_advantages_bad_input():
    from optexp.core.advantages import return_advantages

    x = torch.zeros(3, 2)
    with pytest.raises(ValueError, match="baseline 'mean' unknown: use one of none, time"):
        return_advantages("mean", x)
    with pytest.raises(ValueError, match="needs V"):
        return_advantages("value_function", x)
    with pytest.raises(ValueError, match="needs the samples' within-episode timesteps"):
        return_advantages("time", x)
