"""The library skips torch's support check only for values a distribution itself drew."""

from __future__ import annotations

import pytest
import torch
from torch.distributions import Bernoulli, Categorical, Normal

from optexp import scg
from optexp.scg.record import own_log_prob


def test_own_log_prob_equals_log_prob_and_restores_validation() -> None:
    torch.manual_seed(0)
    cases = [
        (Categorical(logits=torch.randn(5, 3)), torch.full((5,), 7)),
        (Bernoulli(logits=torch.randn(4)), torch.full((4,), 0.5)),
        (Normal(torch.zeros(3), 2.0), None),
    ]
    for d, outside in cases:
        v = d.sample()
        torch.testing.assert_close(own_log_prob(d, v), d.log_prob(v), rtol=0, atol=0)
        assert d._validate_args is True  # still validating afterwards
        if outside is not None:
            with pytest.raises(ValueError):
                d.log_prob(outside)


def test_a_replayed_or_fixed_value_outside_the_support_is_still_refused() -> None:
    t = torch.zeros(3, requires_grad=True)
    with scg.trace() as tr:
        x = scg.sample("x", Bernoulli(logits=t.expand(4, 3)))
        scg.cost("c", x.sum(-1))
    old = tr.to_sample()
    old.stochastic["x"].value = torch.full((4, 3), 2.0)  # not a Bernoulli value
    with pytest.raises(ValueError, match="support"), scg.trace(replay=old):
        scg.sample("x", Bernoulli(logits=t.expand(4, 3)))
    g = scg.Graph()
    g.stochastic("y", lambda: Bernoulli(logits=t))
    g.cost("c", lambda y: y.sum(-1), "y")
    from optexp.scg.execute import run_graph

    assert run_graph(g, n=2, seed=0, fixed={"y": torch.ones(2, 3)}).costs.tolist() == [3.0, 3.0]
    with pytest.raises(ValueError, match="support"):
        run_graph(g, n=2, seed=0, fixed={"y": torch.full((2, 3), 3.0)})
