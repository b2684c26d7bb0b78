"""Issue 8: every misuse is one SCGError line that names the node."""

from __future__ import annotations

import pytest
import torch
from scg_cases import D
from torch.distributions import Normal

from optexp import scg


def _graph(loc: torch.Tensor, validate: bool | None = None) -> scg.Graph:
    g = scg.Graph()
    t = g.input("t", loc)
    x = g.stochastic("x", lambda t: Normal(t, 1.0, validate_args=validate), t)
    g.cost("f", lambda x: x**2, x)
    return g


@pytest.mark.parametrize("n", [True, 0, -3, 2.5])
def test_bad_n(n) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(scg.NodeSpecError, match=rf"n={n!r} is not allowed; use a positive int"):
        _graph(torch.tensor(0.0)).sample(n=n)


def test_nan_parameter_names_the_node() -> None:
    nan = torch.tensor(float("nan"), dtype=D, requires_grad=True)
    with pytest.raises(scg.InvalidValueError, match=r"^node 'x': invalid distribution arguments"):
        _graph(nan, validate=True).sample(n=4)
    s = _graph(nan, validate=False).sample(n=4)
    with pytest.raises(
        scg.InvalidValueError, match=r"^node 'x': the log-probability .* not finite"
    ):
        s.surrogate()


def test_invalid_distribution_arguments_name_the_node() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(-1.0, dtype=D))
    x = g.stochastic("x", lambda t: Normal(0.0, t), t)  # negative scale
    g.cost("f", lambda x: x, x)
    with pytest.raises(scg.InvalidValueError, match=r"^node 'x': invalid distribution arguments"):
        g.sample(n=4)


def test_wrong_number_of_arguments_is_refused_when_the_node_is_added() -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.0))
    u = g.input("u", torch.tensor(1.0))
    with pytest.raises(
        scg.NodeSpecError, match=r"node 'y': function\(a\) cannot take its 2 parent"
    ):
        g.deterministic("y", lambda a: a, t, u)
    with pytest.raises(scg.NodeSpecError, match=r"node 'x': function\(a, b\) cannot take its 1"):
        g.stochastic("x", lambda a, b: Normal(a, b), t)
    with pytest.raises(scg.NodeSpecError, match=r"node 'f': function\(\) cannot take its 1"):
        g.cost("f", lambda: 0.0, t)
    g.cost("ok", lambda *vals: vals[0], t, u)  # varargs are fine


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_costs_name_the_cost(bad: float) -> None:
    g = scg.Graph()
    t = g.input("t", torch.tensor(0.0, dtype=D))
    x = g.stochastic("x", lambda t: Normal(t, 1.0), t)
    g.cost("f", lambda x: x * bad, x)
    s = g.sample(n=4)
    for form in ("logprob", "ratio", "dice"):
        with pytest.raises(scg.InvalidValueError, match=r"^cost 'f' has a NaN or infinite value"):
            s.surrogate(form)


def test_errors_are_one_line() -> None:
    nan = torch.tensor(float("nan"), dtype=D)
    with pytest.raises(scg.SCGError) as e:
        _graph(nan, validate=True).sample(n=4)
    assert "\n" not in str(e.value)
