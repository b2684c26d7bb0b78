"""Issue 8: the tracer never drops provenance silently; every way out of torch raises."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scg_cases import D
from torch.distributions import Bernoulli, Normal

from optexp import scg

N = 40_000


def _normal(n: int = 8) -> tuple[torch.Tensor, torch.Tensor]:
    th = torch.tensor(0.3, dtype=D, requires_grad=True)
    return th, Normal(th.expand(n), 1.0)  # type: ignore[return-value]


def test_return_types_keep_values_indices_and_provenance() -> None:
    th, _ = _normal()
    with scg.trace():
        x = scg.sample("x", Normal(th.expand(8, 3), 1.0))
        for res in (
            torch.max(x, 1),
            x.min(dim=1),
            x.sort(dim=1),
            x.topk(2, dim=1),
            x.median(dim=1),
        ):
            assert isinstance(res, tuple) and type(res).__module__ == "torch.return_types"
            assert scg.provenance(res.values) == {"x"}
            assert scg.provenance(res.indices) == {"x"}


def _set_mask(r: torch.Tensor, x: torch.Tensor) -> None:
    r[x > 0] = 3.0


def _set_slice(r: torch.Tensor, x: torch.Tensor) -> None:
    r[:2] = x[:2]


def _iadd(r: torch.Tensor, x: torch.Tensor) -> None:
    r += x


@pytest.mark.parametrize(
    "write",
    [
        _set_mask,
        _set_slice,
        lambda r, x: r.copy_(x),
        lambda r, x: r.add_(x),
        _iadd,
        lambda r, x: r.masked_fill_(x > 0, 1.0),
        lambda r, x: torch.add(x, 1.0, out=r),
        lambda r, x: torch.mul(x, 2.0, out=r),
    ],
    ids=[
        "setitem_mask",
        "setitem_value",
        "copy_",
        "add_",
        "iadd",
        "masked_fill_",
        "add_out",
        "mul_out",
    ],
)
def test_in_place_writes_into_untracked_tensors_raise(write) -> None:  # type: ignore[no-untyped-def]
    _, dist = _normal()
    with (
        pytest.raises(scg.TraceError, match=r"in-place write .* samples \['x'\] into an untracked"),
        scg.trace(),
    ):
        x = scg.sample("x", dist)
        write(torch.ones(8, dtype=D), x)


@pytest.mark.parametrize(
    "escape",
    [
        lambda x: x.numpy(),
        lambda x: np.asarray(x),
        lambda x: x.tolist(),
        lambda x: x[0].item(),
        lambda x: float(x[0]),
        lambda x: int(x[0]),
        lambda x: bool(x[0] > 0),  # `if x[0] > 0:`
    ],
    ids=["numpy", "asarray", "tolist", "item", "float", "int", "bool"],
)
def test_leaving_torch_raises_in_auto_mode(escape) -> None:  # type: ignore[no-untyped-def]
    _, dist = _normal()
    with pytest.raises(scg.TraceError, match=r"leaves torch and loses its provenance"), scg.trace():
        escape(scg.sample("x", dist))
    with scg.trace("time"):  # the opt-in mode for programs that leave torch
        escape(scg.sample("x", dist))


def test_torch_tensor_copy_raises() -> None:
    _, dist = _normal()
    msg = r"torch\.tensor\(t\) or r\.new_tensor\(t\) inside scg\.trace"
    with pytest.raises(scg.TraceError, match=msg), scg.trace():
        torch.tensor(scg.sample("x", dist))
    with pytest.raises(scg.TraceError, match=msg), scg.trace():
        torch.ones(8, dtype=D).new_tensor(scg.sample("x", dist))
    # a list of 0-d values goes through __float__
    with pytest.raises(scg.TraceError, match="leaves torch"), scg.trace():
        x = scg.sample("x", dist)
        torch.tensor([x[0], x[1]])


def test_vmap_raises() -> None:
    _, dist = _normal()
    with pytest.raises(scg.TraceError, match=r"torch\.func transforms \(vmap\)"), scg.trace():
        torch.func.vmap(lambda v: v * 2.0)(scg.sample("x", dist))


def test_distribution_validation_inside_torch_is_allowed() -> None:
    # Normal(...) validates its (traced) arguments with `if not valid.all():` inside torch.
    _, dist = _normal()
    with scg.trace() as t:
        x = scg.sample("x", dist)
        y = scg.sample("y", Normal(x, torch.ones_like(x), validate_args=True))
        scg.cost("f", y)
    assert t.influenced("x") == {"y", "f"}


def test_writes_into_tracked_tensors_reach_earlier_views() -> None:
    th, dist = _normal()
    with scg.trace() as t:
        x = scg.sample("x", dist)
        y = scg.sample("y", Normal(torch.zeros(8, dtype=D), 1.0))
        r = x.clone()
        view = r[:4]  # taken before the write
        r[:4] = y[:4]
        r2 = x.clone()
        r2.add_(y)
        scg.cost("f", torch.cat([view, view]) * th)
        scg.cost("g", r2)
        assert scg.provenance(view) == {"x", "y"} and scg.provenance(r) == {"x", "y"}
    assert t.to_sample().stochastic["y"].influenced_costs == ("f", "g")


def test_mask_write_raises_and_torch_where_is_unbiased() -> None:
    # The program: r = ones; r[x > 0] = 3; cost = θ·r. Silently 2.15 vs the exact
    # gradient before; now refused, and the out-of-place form is unbiased.
    th, _ = _normal()
    with pytest.raises(scg.TraceError, match="in-place write"), scg.trace():
        x = scg.sample("x", Normal(th.expand(16), 1.0))
        r = torch.ones(16, dtype=D)
        r[x > 0] = 3.0
    torch.manual_seed(0)
    with scg.trace() as t:
        x = scg.sample("x", Normal(th.expand(N), 1.0))
        r = torch.where(x > 0, 3.0, torch.ones_like(x))
        scg.cost("f", th * r)
    st = scg.estimator_stats(scg.per_sample_gradients(t.surrogate(reduction="none"), th))
    # E[θ r] = θ (1 + 2 Φ(θ)); d/dθ = 1 + 2 Φ(θ) + 2 θ φ(θ).
    tt = th.detach()
    phi = torch.exp(-(tt**2) / 2) / np.sqrt(2 * np.pi)
    exact = 1 + 2 * torch.special.ndtr(tt) + 2 * tt * phi
    assert abs(st.mean - exact) < 4 * st.stderr, (st.mean, exact, st.stderr)


def test_constant_and_data_only_costs_are_influenced_by_nothing() -> None:
    # Before: a constant cost was added to every Q̂ (unbiased, 14,000× the variance for 100).
    th, _ = _normal()
    data = torch.linspace(0.0, 1.0, 64, dtype=D)
    per = []
    for extra in (False, True):
        torch.manual_seed(0)
        with scg.trace() as t:
            x = scg.sample("x", Normal(th.expand(64), 1.0))
            scg.cost("f", (x - 1.0) ** 2)
            if extra:
                scg.cost("const", torch.tensor(100.0, dtype=D))
                scg.cost("data", data * 5.0)
        assert t.to_sample().stochastic["x"].influenced_costs == ("f",)
        per.append(scg.per_sample_gradients(t.surrogate(reduction="none"), th))
    torch.testing.assert_close(per[1], per[0], rtol=0, atol=0)


def test_non_finite_costs_and_log_probs_raise() -> None:
    _, dist = _normal()
    with scg.trace() as t:
        x = scg.sample("x", dist)
        scg.cost("f", x * float("nan"))
    with pytest.raises(scg.InvalidValueError, match="cost 'f' has a NaN"):
        t.surrogate()
    with scg.trace() as t:
        scg.cost("f", torch.tensor([1.0, float("inf")]))
    with pytest.raises(scg.InvalidValueError, match="cost 'f' has a NaN or infinite"):
        t.surrogate()
    bad = Normal(torch.tensor([0.0, float("nan")]), 1.0, validate_args=False)
    with scg.trace() as t:
        scg.cost("g", scg.sample("x", bad) * 0.0 + 1.0)
    with pytest.raises(scg.InvalidValueError, match=r"node 'x': the log-probability"):
        t.surrogate()


def test_empty_trace_raises() -> None:
    with pytest.raises(scg.TraceError, match=r"cost 'f' has shape \[0\]"), scg.trace() as t:
        x = scg.sample("x", Bernoulli(torch.zeros(0)))
        scg.cost("f", x)
        t.surrogate()
