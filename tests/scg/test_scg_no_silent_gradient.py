"""Issue 22: code a user would plausibly write gets the right gradient or a one-line SCGError.

Each item of the issue: a refused program asserts the specific error (naming the node and the
op); a handled one is checked against its exact gradient within 4 standard errors.
"""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from scg_cases import D
from torch.distributions import Bernoulli, Normal, Uniform

from optexp import scg


def _theta(v: float = 0.4) -> torch.Tensor:
    return torch.tensor(v, dtype=D, requires_grad=True)


def _within(grads: torch.Tensor, exact: float | torch.Tensor) -> tuple[bool, str]:
    """Mean of i.i.d. gradient estimates ``[R, ...]`` within 4 s.e. of ``exact``."""
    st = scg.estimator_stats(grads)
    ok = bool(torch.all((st.mean - torch.as_tensor(exact, dtype=D)).abs() < 4 * st.stderr))
    return ok, f"mean {st.mean.tolist()} exact {exact} s.e. {st.stderr.tolist()}"


def _per_sample(tr: scg.Tracer, t: torch.Tensor) -> torch.Tensor:
    return scg.per_sample_gradients(tr.surrogate(reduction="none"), t)


# ---------------------------------------------------------------- 1. drops after a pathwise sample
def test_detached_pathwise_sample_beside_a_regularizer_is_refused() -> None:
    t = _theta()
    with scg.trace(), pytest.raises(scg.TraceError, match=r"cost 'f' .*'Tensor.detach'.*\['x'\]"):
        x = scg.sample("x", Normal(t.expand(8), 1.0), reparam=True)
        scg.cost("f", x.detach() ** 2 + 0.1 * t**2)


@pytest.mark.parametrize(
    "step",
    [lambda x: (x > 0).to(D), lambda x: x.argmax(-1, keepdim=True).expand_as(x).to(D)],
    ids=["gt", "argmax"],
)
def test_step_of_a_pathwise_sample_into_a_score_node_is_refused(step) -> None:  # type: ignore[no-untyped-def]
    t, s = _theta(), _theta(0.7)
    with (
        scg.trace(),
        pytest.raises(scg.Condition1Error, match=r"sample 'y' depends on op '(gt|argmax)'"),
    ):
        x = scg.sample("x", Normal(t.expand(8, 2), 1.0), reparam=True)
        scg.sample("y", Bernoulli(logits=s * step(x)))


def test_step_of_a_pathwise_sample_alone_gives_a_one_line_error() -> None:
    # before: torch's "element 0 of tensors does not require grad" at backward()
    t = _theta()
    with scg.trace(), pytest.raises(scg.Condition1Error, match=r"cost 'f' depends on op 'gt'"):
        x = scg.sample("x", Normal(t.expand(8), 1.0), reparam=True)
        scg.cost("f", (x > 0).to(D))


def test_numpy_round_trip_of_a_pathwise_sample_in_time_mode_is_refused() -> None:
    t = _theta()
    with (
        scg.trace("time"),
        pytest.raises(scg.TraceError, match=r"numpy\(\) of a value whose gradient was cut"),
    ):
        x = scg.sample("x", Normal(t.expand(8), 1.0), reparam=True)
        scg.cost("f", torch.as_tensor(np.sin(x.detach().numpy())) + 0.1 * t**2)
    with scg.trace(
        "time"
    ) as tr:  # a step in time mode (no tracking): found when the sample is built
        x = scg.sample("x", Normal(t.expand(8), 1.0), reparam=True)
        scg.cost("f", torch.round(x) + 0.1 * t**2)
    with pytest.raises(scg.TraceError, match=r"pathwise samples \['x'\] reach no cost"):
        tr.to_sample()


def test_continuous_mask_of_a_pathwise_sample_is_unbiased() -> None:
    # E[relu(x)^2 + 0.1 t^2], x ~ N(t, 1): d/dt = 2tΦ(t) + 2φ(t) + 0.2t (closed form)
    t = _theta()
    with scg.trace() as tr:
        x = scg.sample("x", Normal(t.expand(40_000), 1.0), reparam=True)
        scg.cost("f", torch.where(x > 0, x, 0.0) ** 2 + 0.1 * t**2)
    tv = float(t)
    phi, cdf = math.exp(-tv * tv / 2) / math.sqrt(2 * math.pi), 0.5 * (1 + math.erf(tv / 2**0.5))
    ok, msg = _within(_per_sample(tr, t), 2 * tv * cdf + 2 * phi + 0.2 * tv)
    assert ok, msg


# ---------------------------------------------------------------- 2 and 7. costs that mix samples
def _repeat(program, t: torch.Tensor, reps: int) -> torch.Tensor:  # type: ignore[no-untyped-def]
    out = []
    for r in range(reps):
        torch.manual_seed(r)
        t.grad = None
        with scg.trace() as tr:
            program(t)
        tr.surrogate().backward()
        out.append(t.grad.clone())  # type: ignore[union-attr]
    return torch.stack(out)


def test_batch_level_cost_beside_per_sample_costs_is_scaled_right() -> None:
    # x_i ~ N(t, 1), n = 4: E[mean(x)] + E[x_i^2] = t + t^2 + 1, d/dt = 1 + 2t = 1.8
    def program(t: torch.Tensor) -> None:
        x = scg.sample("x", Normal(t.expand(4), 1.0))
        scg.cost("batch", x.mean())
        scg.cost("each", x**2)

    ok, msg = _within(_repeat(program, _theta(), 1000), 1.8)
    assert ok, msg


def test_batch_level_cost_of_bernoulli_draws() -> None:
    # x_i ~ Bern(σ(s)), n = 4: E[mean(x)^2] = p(1-p)/4 + p^2, d/ds = p(1-p)((1-2p)/4 + 2p)
    def program(s: torch.Tensor) -> None:
        x = scg.sample("x", Bernoulli(logits=s.expand(4)))
        scg.cost("c", x.mean() ** 2)

    s = _theta(0.7)
    p = 1 / (1 + math.exp(-0.7))
    ok, msg = _within(_repeat(program, s, 1000), p * (1 - p) * ((1 - 2 * p) / 4 + 2 * p))
    assert ok, msg


def test_normalized_cost_is_treated_as_batch_level_with_a_warning() -> None:
    # c_i = x_i − mean(x): E = 0 exactly, so d/dt = 0 (before: 0.99)
    def program(t: torch.Tensor) -> None:
        x = scg.sample("x", Normal(t.expand(4), 1.0))
        scg.cost("c", x - x.mean())

    with pytest.warns(scg.SCGWarning, match=r"cost 'c' mixes the samples of \['x'\] \(op 'mean'\)"):
        grads = _repeat(program, _theta(), 1000)
    ok, msg = _within(grads, 0.0)
    assert ok, msg


@pytest.mark.parametrize(
    "couple",
    [lambda x: x * x.mean(), lambda x: x * x.flip(0), lambda x: x * x[torch.tensor([1, 0, 3, 2])]],
    ids=["mean", "flip", "perm"],
)
def test_coupled_costs_are_unbiased(couple) -> None:  # type: ignore[no-untyped-def]
    # n = 4: E[x_i · mean(x)] = t^2 + 1/4 (d/dt = 2t); E[x_i x_j] = t^2 for i ≠ j (d/dt = 2t)
    def program(t: torch.Tensor) -> None:
        x = scg.sample("x", Normal(t.expand(4), 1.0))
        scg.cost("c", couple(x))

    with pytest.warns(scg.SCGWarning):
        grads = _repeat(program, _theta(), 1000)
    ok, msg = _within(grads, 0.8)
    assert ok, msg


def test_leave_one_out_baseline_with_a_coupled_cost_is_refused() -> None:
    t = _theta()
    with scg.trace() as tr:
        x = scg.sample("x", Normal(t.expand(4), 1.0), baseline=scg.BatchAverage())
        scg.cost("c", x - x.mean())
    with pytest.warns(scg.SCGWarning), pytest.raises(scg.BaselineError, match=r"node 'x'.*mix the"):
        tr.surrogate()


@pytest.mark.parametrize(
    ("fn", "op"),
    [
        (lambda x: x - x.mean(), "mean"),
        (lambda x: x * x.flip(0), "flip"),
        (lambda x: x.cumsum(0), "cumsum"),
        (lambda x: x[torch.randperm(x.shape[0])], "__getitem__"),
        (lambda x: torch.ones(8, 8, dtype=D) @ x, "matmul"),
    ],
)
def test_explicit_graph_refuses_a_node_that_mixes_samples(fn, op: str) -> None:  # type: ignore[no-untyped-def]
    g = scg.Graph()
    th = g.input("t", _theta())
    x = g.stochastic("x", lambda t: Normal(t, 1.0), th)
    g.cost("c", fn, x)
    with pytest.raises(scg.NodeSpecError, match=rf"node 'c': op '{op}' mixes the samples"):
        g.sample(n=8, seed=0)


# ---------------------------------------------------------------- 3. a baseline sharing a trunk
class _SharedHead(torch.nn.Module):
    def __init__(self, trunk: torch.nn.Linear) -> None:
        super().__init__()
        self.trunk, self.head = trunk, torch.nn.Linear(1, 1).double()

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        return self.head(torch.tanh(self.trunk(u)))[:, 0]


def test_learned_baseline_sharing_the_policy_trunk_leaves_its_gradient_unbiased() -> None:
    torch.manual_seed(0)
    n = 40_000
    trunk = torch.nn.Linear(1, 1).double()
    base = scg.LearnedBaseline(_SharedHead(trunk), center=False)
    u = torch.randn(n, 1, dtype=D)
    with scg.trace() as tr:
        a = scg.sample("a", Bernoulli(logits=trunk(u)[:, 0]), baseline=base, baseline_inputs=(u,))
        scg.cost("c", (a - 0.7) ** 2)
    w = trunk.weight
    grads = scg.per_sample_gradients(tr.surrogate(reduction="none"), w)
    # exact: E[c | u] = 0.09 p + 0.49 (1 − p), d/dw = −0.4 p (1 − p) u, averaged over the u
    p = torch.sigmoid(trunk(u)[:, 0]).detach()
    exact = float((-0.4 * p * (1 - p) * u[:, 0]).mean())
    ok, msg = _within(grads.reshape(n, -1), exact)
    assert ok, msg
    assert base.shared == {"trunk.weight", "trunk.bias"}
    # the baseline's own head is still fit
    head_w = base.module.head.weight  # type: ignore[union-attr]
    head_w.grad = None
    tr.surrogate().backward()
    assert head_w.grad is not None and float(head_w.grad.abs()) > 0


# ---------------------------------------------------------------- 4. a draw outside scg.sample
def test_forgotten_scg_sample_is_refused() -> None:
    t = _theta()
    with (
        scg.trace(),
        pytest.raises(scg.TraceError, match=r"cost 'f'.*Normal.sample\(\) outside scg.sample"),
    ):
        x = Normal(t.expand(8), 1.0).sample()
        scg.cost("f", x**2)
    with scg.trace(), pytest.raises(scg.TraceError, match=r"sample 'y'.*Bernoulli.sample\(\)"):
        x = Bernoulli(logits=t.expand(8)).sample()
        scg.sample("y", Normal(x, 1.0))


def test_parameter_free_noise_outside_scg_sample_is_fine() -> None:
    # x = t + ε with ε from Normal(0, 1).sample(): a pathwise draw written by hand, d/dt E[x²] = 2t
    t = _theta()
    with scg.trace() as tr:
        eps = Normal(torch.zeros(40_000, dtype=D), 1.0).sample()
        z = scg.sample("z", Bernoulli(probs=torch.full((40_000,), 0.5, dtype=D)))
        scg.cost("f", (t + eps) ** 2 + 0 * z)
    ok, msg = _within(_per_sample(tr, t), 0.8)
    assert ok, msg


# ---------------------------------------------------------------- 5. integer-valued ops
@pytest.mark.parametrize("op", ["round", "floor", "ceil", "sign", "trunc"])
def test_integer_valued_op_on_a_pathwise_sample_is_refused_in_both_front_ends(op: str) -> None:
    fn = getattr(torch, op)
    t = _theta()
    with scg.trace(), pytest.raises(scg.Condition1Error, match=rf"cost 'f' depends on op '{op}'"):
        x = scg.sample("x", Normal(t.expand(8), 1.0), reparam=True)
        scg.cost("f", fn(x) + 0.1 * t**2)
    g = scg.Graph()
    th = g.input("t", _theta())
    x = g.stochastic("x", lambda t: Normal(t, 1.0), th, reparam=True)
    g.cost("f", lambda x, t: fn(x) + 0.1 * t**2, x, th)
    with pytest.raises(
        scg.Condition1Error,
        match=rf"node 'f' drops the gradient of parent\(s\) \['x'\], at op '{op}'",
    ):
        g.sample(n=8, seed=0)


# ---------------------------------------------------------------- 6. parameter round trips
def test_parameter_round_trips_are_refused() -> None:
    t = _theta()
    for trip, match in [
        (lambda t: t.item(), r"Tensor.item\(\) of a tensor of shape \[\] that requires grad"),
        (lambda t: float(t), r"Tensor.float\(\) of a tensor of shape \[\]"),
        (lambda t: t.detach().numpy(), r"Tensor.numpy\(\) of a value whose gradient was cut"),
    ]:
        with scg.trace(), pytest.raises(scg.TraceError, match=match):
            x = scg.sample("x", Normal(t.expand(8), 1.0))
            scg.cost("f", torch.as_tensor(trip(t), dtype=D) * x**2)
    with (
        scg.trace(),
        pytest.raises(scg.TraceError, match=r"cost 'f' .*'Tensor.detach' on a tensor"),
    ):
        x = scg.sample("x", Normal(t.expand(8), 1.0))
        scg.cost("f", t.detach() * x**2)
    with scg.trace(), pytest.raises(scg.TraceError, match=r"sample 'x' .*under torch.no_grad"):
        with torch.no_grad():
            y = scg.sample("y", Normal(torch.zeros(8, dtype=D), 1.0)) * t
        scg.sample("x", Normal(y, 1.0))


def test_parameter_used_directly_is_unbiased() -> None:
    # t·x², x ~ N(t, 1): E = t(t² + 1), d/dt = 3t² + 1 = 1.48 (before, with t.item(): 0.32)
    t = _theta()
    with scg.trace() as tr:
        x = scg.sample("x", Normal(t.expand(40_000), 1.0))
        scg.cost("f", t * x**2)
    ok, msg = _within(_per_sample(tr, t), 1.48)
    assert ok, msg


# ---------------------------------------------------------------- 8. support that moves with θ
@pytest.mark.parametrize("make", [lambda t: Uniform(0.0, t), lambda t: Uniform(t, t + 1.0)])
def test_score_function_with_a_parameter_dependent_support_is_refused(make) -> None:  # type: ignore[no-untyped-def]
    t = _theta(1.5)
    with (
        scg.trace(),
        pytest.raises(scg.NodeSpecError, match=r"sample 'x': the support of Uniform depends"),
    ):
        scg.sample("x", make(t.expand(8)))
    g = scg.Graph()
    th = g.input("t", _theta(1.5))
    x = g.stochastic("x", lambda t: make(t), th)
    g.cost("f", lambda x: x, x)
    with pytest.raises(scg.NodeSpecError, match=r"node 'x': the support of Uniform depends"):
        g.sample(n=8, seed=0)


def test_pathwise_uniform_with_a_moving_support_is_unbiased() -> None:
    # x ~ U(0, t): E[x²] = t²/3, d/dt = 2t/3 = 1
    t = _theta(1.5)
    with scg.trace() as tr:
        x = scg.sample("x", Uniform(torch.zeros(40_000, dtype=D), t.expand(40_000)), reparam=True)
        scg.cost("f", x**2)
    ok, msg = _within(_per_sample(tr, t), 1.0)
    assert ok, msg


# ---------------------------------------------------------------- 9. writes after recording
def test_in_place_write_into_a_recorded_cost_is_refused() -> None:
    t = _theta()
    with (
        scg.trace(),
        pytest.raises(scg.TraceError, match=r"in-place add_ on cost 'c' after it was recorded"),
    ):
        x = scg.sample("x", Normal(t.expand(8), 1.0))
        c = x**2
        scg.cost("c", c)
        c += x
    with scg.trace() as tr:  # a cost of parameters only is untracked: found by its version
        scg.sample("x", Normal(t.expand(8), 1.0))
        c = t * torch.ones(8, dtype=D)
        scg.cost("c", c)
        with torch.no_grad():
            c.add_(1.0)
    with pytest.raises(scg.NodeSpecError, match=r"cost 'c' was modified in place"):
        tr.surrogate()


def test_explicit_node_writing_into_an_earlier_value_is_refused() -> None:
    g = scg.Graph()
    th = g.input("t", _theta())
    x = g.stochastic("x", lambda t: Normal(t, 1.0), th)
    y = g.deterministic("y", lambda x: x * 2.0, x)
    g.cost("f", lambda y: y, y)
    g.cost("g", lambda y: y.add_(1.0).sum(-1) * 0.0 if y.dim() > 1 else y.add_(1.0) * 0.0, y)
    with pytest.raises(
        scg.NodeSpecError, match=r"node 'g': in-place add_ on the value of node 'y'"
    ):
        g.sample(n=8, seed=0)
    with torch.no_grad(), pytest.raises(scg.NodeSpecError, match=r"node 'y' was modified in place"):
        g.sample(n=8, seed=0)  # no thorough pass: the version check at the end finds it


# ---------------------------------------------------------------- 10. one-line errors
def test_in_place_write_into_a_sample_is_refused() -> None:
    t = _theta()
    with scg.trace(), pytest.raises(scg.TraceError, match=r"in-place mul_ on sample 'z'"):
        z = scg.sample("z", Normal(t.expand(8), 1.0))
        z.mul_(2)


def test_surrogate_without_parameters_says_so() -> None:
    with scg.trace() as tr:
        z = scg.sample("z", Normal(torch.zeros(8, dtype=D), 1.0))
        scg.cost("c", z**2)
    with pytest.raises(scg.NodeSpecError, match=r"depends on no tensor that requires grad"):
        tr.surrogate()
    with torch.no_grad():
        assert torch.isfinite(tr.surrogate())  # the value alone is fine


def test_deepcopy_of_a_sample_keeps_its_gradient_and_provenance() -> None:
    t = _theta()
    with scg.trace() as tr:
        z = scg.sample("z", Normal(t.expand(40_000), 1.0), reparam=True)
        zc = copy.deepcopy(z)
        assert scg.provenance(zc) == {"z"}
        scg.cost("f", zc**2)
    ok, msg = _within(_per_sample(tr, t), 0.8)  # d/dt E[z²] = 2t
    assert ok, msg


def test_nan_masked_by_where_is_refused() -> None:
    t = _theta()
    with scg.trace(), pytest.raises(scg.InvalidValueError, match=r"cost 'f': op 'sqrt'.*NaN"):
        x = scg.sample("x", Normal(t.expand(64), 1.0), reparam=True)
        scg.cost("f", torch.where(x > 0, torch.sqrt(x), 0.0))
    with scg.trace() as tr:  # the safe form
        x = scg.sample("x", Normal(t.expand(64), 1.0), reparam=True)
        scg.cost("f", torch.where(x > 0, torch.sqrt(torch.where(x > 0, x, 1.0)), 0.0))
    tr.surrogate().backward()
    assert t.grad is not None and bool(torch.isfinite(t.grad))


def test_dice_and_ratio_forms_agree_with_logprob_on_a_batch_level_cost() -> None:
    t = _theta()
    torch.manual_seed(0)
    with scg.trace() as tr:
        x = scg.sample("x", Normal(t.expand(6), 1.0))
        scg.cost("batch", x.mean() ** 2)
        scg.cost("each", x)
    grads = []
    for form in ("logprob", "ratio", "dice"):
        (g,) = torch.autograd.grad(tr.surrogate(form), t, retain_graph=True)
        grads.append(g)
    torch.testing.assert_close(grads[1], grads[0])
    torch.testing.assert_close(grads[2], grads[0])
