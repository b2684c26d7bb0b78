"""Exact checks of the distributions: KL, entropy, log-prob, and the Fisher metric M."""

import torch
from torch.autograd.functional import hessian

from optexp.core.distributions import Categorical, DiagGaussian, FactoredCategorical


def _gauss(seed=0, b=3, d=2):
    g = torch.Generator().manual_seed(seed)
    return DiagGaussian(
        torch.randn(b, d, generator=g, dtype=torch.float64),
        0.3 * torch.randn(b, d, generator=g, dtype=torch.float64),
    )


def test_gaussian_matches_torch():
    p, q = _gauss(0), _gauss(1)
    tp = torch.distributions.Normal(p.mean, p.log_std.exp())
    tq = torch.distributions.Normal(q.mean, q.log_std.exp())
    a = p.sample(torch.Generator().manual_seed(2))
    torch.testing.assert_close(p.log_prob(a), tp.log_prob(a).sum(-1))
    torch.testing.assert_close(p.entropy(), tp.entropy().sum(-1))
    torch.testing.assert_close(p.kl(q), torch.distributions.kl_divergence(tp, tq).sum(-1))
    torch.testing.assert_close(p.kl(p), torch.zeros(3, dtype=torch.float64))


def test_categorical_matches_torch():
    g = torch.Generator().manual_seed(0)
    p = Categorical(torch.randn(4, 5, generator=g, dtype=torch.float64))
    q = Categorical(torch.randn(4, 5, generator=g, dtype=torch.float64))
    tp, tq = (
        torch.distributions.Categorical(logits=p.logits),
        torch.distributions.Categorical(logits=q.logits),
    )
    a = p.sample(g)
    torch.testing.assert_close(p.log_prob(a), tp.log_prob(a))
    torch.testing.assert_close(p.entropy(), tp.entropy())
    torch.testing.assert_close(p.kl(q), torch.distributions.kl_divergence(tp, tq))
    torch.testing.assert_close(p.kl(p), torch.zeros(4, dtype=torch.float64))


def test_factored_is_sum_of_factors():
    g = torch.Generator().manual_seed(0)
    sizes = (3, 3, 2)
    p = FactoredCategorical(torch.randn(5, 8, generator=g, dtype=torch.float64), sizes)
    q = FactoredCategorical(torch.randn(5, 8, generator=g, dtype=torch.float64), sizes)
    a = p.sample(g)
    assert a.shape == (5, 3)
    parts = [torch.distributions.Categorical(logits=z) for z in torch.split(p.logits, sizes, -1)]
    qparts = [torch.distributions.Categorical(logits=z) for z in torch.split(q.logits, sizes, -1)]
    torch.testing.assert_close(p.log_prob(a), sum(c.log_prob(a[:, i]) for i, c in enumerate(parts)))
    torch.testing.assert_close(
        p.kl(q),
        sum(torch.distributions.kl_divergence(x, y) for x, y in zip(parts, qparts, strict=True)),
    )
    torch.testing.assert_close(p.kl(p), torch.zeros(5, dtype=torch.float64))


def _check_fisher(dist_old, make):
    """M·v from fisher_product equals the autograd Hessian of kl(old ‖ μ) at μ = μ_old."""
    params = [t.detach()[0] for t in dist_old.params]  # one state
    flat = torch.cat([t.reshape(-1) for t in params])
    shapes = [t.shape for t in params]

    def kl_of(x):
        parts, i = [], 0
        for s in shapes:
            n = int(torch.tensor(s).prod())
            parts.append(x[i : i + n].view(1, *s))
            i += n
        old = make(*[t.unsqueeze(0) for t in params])
        return old.kl(make(*parts)).sum()

    H = hessian(kl_of, flat)
    v = torch.randn(flat.numel(), generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    parts, i = [], 0
    for s in shapes:
        n = int(torch.tensor(s).prod())
        parts.append(v[i : i + n].view(1, *s))
        i += n
    one = make(*[t.unsqueeze(0) for t in params])
    Mv = torch.cat([t.reshape(-1) for t in one.fisher_product(tuple(parts))])
    torch.testing.assert_close(Mv, H @ v)


def test_fisher_metric_gaussian():
    _check_fisher(_gauss(4, b=1, d=3), lambda m, s: DiagGaussian(m, s))


def test_fisher_metric_categorical():
    z = torch.randn(1, 4, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    _check_fisher(Categorical(z), lambda logits: Categorical(logits))


def test_fisher_metric_factored():
    z = torch.randn(1, 8, generator=torch.Generator().manual_seed(6), dtype=torch.float64)
    _check_fisher(
        FactoredCategorical(z, (3, 3, 2)), lambda logits: FactoredCategorical(logits, (3, 3, 2))
    )
