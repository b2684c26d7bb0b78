"""Public constructors take keyword arguments only (the project's rule for classes).

Every public class of every ``optexp`` module is inspected: a constructor parameter that can be
passed by position fails the test unless it is listed below. ``NN_STYLE`` keeps the one obvious
input first, as ``torch.nn`` does (``nn.Linear(in, ...)``); ``RECORDS`` are the dataclass records
written before the rule, whose generated ``__init__`` is positional — a new field in one of them,
or a new record, must be keyword-only (``@dataclass(kw_only=True)``).
"""

from __future__ import annotations

import dataclasses
import enum
import importlib
import inspect
import pkgutil

import pytest

import optexp

NN_STYLE: dict[str, tuple[str, ...]] = {
    "optexp.models.values.ValueFunction": ("obs_dim",),
    "optexp.models.values.ValueFitter": ("vf",),
    "optexp.core.normalization.RunningNormalizer": ("dim",),
    "optexp.scg.baselines.LearnedBaseline": ("module", "*inputs"),
    "optexp.scg.trace.Tracer": ("dependencies",),
}
RECORDS: dict[str, tuple[str, ...]] = {
    "optexp.algos.base.IterationStats": (
        "env_steps", "episodes", "time_sampling", "time_policy", "time_value", "policy", "value",
        "counters", "population", "extra",
    ),
    "optexp.data.Sample": (
        "batch", "env_steps", "episodes", "value_obs", "value_targets",
    ),
    "optexp.core.distributions.DiagGaussian": ("mean", "log_std"),
    "optexp.core.distributions.Categorical": ("logits",),
    "optexp.core.distributions.FactoredCategorical": ("logits", "sizes"),
    "optexp.envs.base.StepResult": ("obs", "rewards", "terminated", "truncated", "final_obs"),
    "optexp.experiments.grid.Cell": ("task", "setting", "seed", "config"),
    "optexp.core.optim.conjugate_gradient.CGResult": (
        "x", "xAx", "residual", "iterations", "nonpositive_curvature",
    ),
    "optexp.core.optim.trust_region.TrustRegionResult": (
        "accepted", "step_fraction", "line_search_steps", "expected_improvement", "improvement",
        "divergence", "cg_residual", "sAs", "cg_iterations", "nonpositive_curvature",
    ),
    "optexp.run.trainer.RunResult": ("run_dir", "rows", "status"),
    "optexp.data.Batch": (
        "obs", "next_obs", "actions", "log_probs", "rewards", "terminated", "truncated",
        "timesteps", "episode_returns", "episode_lengths",
    ),
    "optexp.scg.backprop.Algorithm4Result": ("inputs", "params"),
    "optexp.scg.diagnostics.EstimatorStats": ("mean", "stderr", "var"),
    "optexp.scg.nodes.NodeRef": ("name", "graph_id", "graph"),
    "optexp.scg.nodes.Node": (
        "name", "kind", "parents", "fn", "value", "batched", "reparam", "likelihood",
        "differentiable", "baseline", "extra",
    ),
    "optexp.scg.record.StochasticRecord": (
        "name", "value", "log_prob", "reparam", "influenced_costs", "baseline",
        "baseline_inputs", "baseline_state", "shared",
    ),
    "optexp.scg.record.Sample": (
        "n", "stochastic", "cost_values", "weights", "graph", "values", "batched", "rng_states",
        "baseline_values", "baselines_done", "_q_cache",
    ),
    "optexp.core.theory.FiniteMDP": ("P", "R", "rho0", "gamma"),
    "optexp.core.theory.Evaluation": ("V", "Q", "A", "eta", "rho"),
    "optexp.core.theory.PolicyIterationLog": ("eta", "bound", "kl"),
}  # fmt: skip

_POSITIONAL = (
    inspect.Parameter.POSITIONAL_ONLY,
    inspect.Parameter.POSITIONAL_OR_KEYWORD,
    inspect.Parameter.VAR_POSITIONAL,
)


def public_classes() -> dict[str, type]:
    """``{module.Class: class}`` for every public class defined in an optexp module that has
    constructor parameters (exceptions, enums and protocols are left out)."""
    out: dict[str, type] = {}
    for info in pkgutil.walk_packages(optexp.__path__, "optexp."):
        mod = importlib.import_module(info.name)
        for name, cls in vars(mod).items():
            if name.startswith("_") or not inspect.isclass(cls) or cls.__module__ != mod.__name__:
                continue
            if issubclass(cls, BaseException | enum.Enum) or getattr(cls, "_is_protocol", False):
                continue
            if cls.__init__ is object.__init__:  # no constructor parameters at all
                continue
            out[f"{mod.__name__}.{name}"] = cls
    return out


def positional_parameters(cls: type) -> tuple[str, ...]:
    """The constructor parameters of ``cls`` that can be given by position (``self`` aside)."""
    params = inspect.signature(cls.__init__).parameters.values()  # type: ignore[misc]
    return tuple(
        ("*" if p.kind is inspect.Parameter.VAR_POSITIONAL else "") + p.name
        for p in params
        if p.kind in _POSITIONAL and p.name != "self"
    )


def test_the_walk_finds_the_public_classes():
    """The inspection below sees the classes it is meant to guard."""
    found = public_classes()
    for name in (
        "optexp.config.TrainConfig",
        "optexp.models.values.ValueFitter",
        "optexp.models.policies.GaussianPolicy",
        "optexp.sampling.single_path.SinglePathSampler",
        "optexp.sampling.vine.VineSampler",
        "optexp.envs.cartpole.ContinuousCartPole",
        "optexp.run.logger.RunLogger",
        "optexp.algos.base.PopulationStats",
    ):
        assert name in found, name
    for listed in (*NN_STYLE, *RECORDS):
        assert listed in found, f"{listed} is allowlisted but no longer exists"


@pytest.mark.parametrize("name", sorted(public_classes()))
def test_constructor_parameters_are_keyword_only(name):
    cls = public_classes()[name]
    allowed = NN_STYLE.get(name, ()) + (
        RECORDS.get(name, ()) if dataclasses.is_dataclass(cls) else ()
    )
    extra = [p for p in positional_parameters(cls) if p not in allowed]
    assert not extra, f"{name}({', '.join(extra)}, ...): make these keyword-only (after a '*')"


def test_positional_calls_are_refused():
    """The constructors the audit named refuse positional arguments (a silent mix-up of, e.g.,
    ValueFitter's max_kl and iters is no longer possible)."""
    from optexp.envs.cartpole import ContinuousCartPole
    from optexp.models.policies import GaussianPolicy
    from optexp.models.values import ValueFitter, ValueFunction

    vf = ValueFunction(3, hidden=(4,))
    with pytest.raises(TypeError):
        ValueFitter(vf, "adam", 0.1, 5)  # type: ignore[misc]
    with pytest.raises(TypeError):
        GaussianPolicy(4, 1)  # type: ignore[misc]
    with pytest.raises(TypeError):
        ContinuousCartPole(3)  # type: ignore[misc]
    with pytest.raises(TypeError):
        optexp.TrainConfig("cartpole")  # type: ignore[misc]
