"""Surrogate losses of a sampled stochastic computation graph (sec. 5.3.2, 5.3.3, 5.4, 5.9).

All forms share one convention: we *minimize* ``E[Σ_c c]``; the gradient of the returned scalar is
an unbiased estimate of ``∇_Θ E[Σ_c c]`` (Corollary 1), averaged over the ``n`` samples.

* ``form="logprob"``: ``L = Σ_w log p(w | DEPS_w) (Q̂_w − b_w) + Σ_c c`` (Corollary 1, Theorem 2).
* ``form="ratio"``: ``L = Σ_w p(w | DEPS_w)/p̂_w (Q̂_w − b_w) + Σ_c c`` (the ratio form after
  Corollary 1); its value at the sampling point is ``Σ_w (Q̂_w − b_w) + Σ_c ĉ``.
* ``form="dice"``: ``L = Σ_c □(Σ_{w ≺ c} log p_w) c + Σ_w (1 − □(log p_w)) b_w`` with the MagicBox
  ``□(τ) = exp(τ − ⊥τ)``: every derivative order is unbiased (sec. 5.3.3), so Hessian-vector
  products of ``E[Σ c]`` come from double backprop; its value equals ``Σ_c ĉ``.

The plain forms treat ``Q̂`` as a constant, so their *second* derivatives miss the terms in which
θ changes the distribution of the costs; only ``"dice"`` is valid for higher order.
"""

from __future__ import annotations

import torch
from torch import Tensor

from .baselines import BatchAverage, LearnedBaseline
from .errors import BaselineError, MMBoundError, NodeSpecError
from .gradcheck import grad_leaves
from .nodes import NodeKind
from .record import Sample
from .tracked import CURRENT, outside_trace

__all__ = ["FORMS", "importance_surrogate", "magic_box", "mm_bound", "surrogate"]

FORMS = ("logprob", "ratio", "dice")


def magic_box(tau: Tensor) -> Tensor:
    """DiCE MagicBox ``□(τ) = exp(τ − stop_grad(τ))``: value 1, ``∇□(τ) = □(τ) ∇τ`` (sec. 5.3.3)."""
    return torch.exp(tau - tau.detach())


def _reduce(sample: Sample, per: Tensor, reduction: str) -> Tensor:
    if reduction == "none":
        return per
    if reduction == "mean":
        if sample.weights is None:
            return per.mean()
        return (sample.weights.detach() * per).sum()
    if reduction == "sum":
        return per.sum()
    raise NodeSpecError(f"reduction={reduction!r} is not allowed; use 'mean', 'sum' or 'none'")


def baseline_values(sample: Sample, *, fit: bool = True) -> tuple[dict[str, Tensor], Tensor | None]:
    """Every Theorem-2 baseline of ``sample``: ``({node: b [n] detached}, fit loss [n] or None)``.

    ``b`` is computed once per sample (the first call) from the baselines' states and inputs
    recorded at sampling time: all sites predict before any site updates, so ``b`` never sees the
    current sample's ``Q̂`` — not through a baseline shared by two sites, not through a second
    ``surrogate()`` call. Later calls reuse ``b`` (and rebuild the fit loss's gradient path).
    """
    sites = [
        (name, rec)
        for name, rec in sample.stochastic.items()
        if rec.baseline is not None and rec.is_score
    ]
    fresh: dict[str, Tensor] = {}
    if not sample.baselines_done:
        for name, rec in sites:
            assert rec.baseline is not None
            if rec.pooled_costs and isinstance(rec.baseline, BatchAverage):
                raise BaselineError(
                    f"node {name!r}: the leave-one-out baseline needs costs of independent"
                    f" samples, but costs {list(rec.pooled_costs)} mix the samples (each"
                    " sample's Q̂ depends on the others); use 'running' or a LearnedBaseline"
                )
            if rec.shared and isinstance(rec.baseline, BatchAverage):
                raise BaselineError(
                    f"node {name!r}: the leave-one-out baseline needs an independent draw per"
                    " sample, but this is one draw shared by all samples (its other samples"
                    " depend on it); use 'running' or a LearnedBaseline"
                )
            fresh[name] = rec.baseline.predict(
                rec.baseline_inputs,
                sample.q_hat(name),
                state=rec.baseline_state,
                weights=sample.weights,
            )
        for name, rec in sites:  # updates only after every prediction
            assert rec.baseline is not None
            rec.baseline.update(sample.q_hat(name), weights=sample.weights)
        sample.baseline_values = {k: v.detach() for k, v in fresh.items()}
        sample.baselines_done = True
        sample._fresh = fresh  # predictions with their gradient path, for this call's fit
    out = sample.baseline_values
    return out, (baseline_fit_loss(sample) if fit else None)


def baseline_fit_loss(sample: Sample, estimator: Tensor | None = None) -> Tensor | None:
    """The learned baselines' regression loss onto ``Q̂`` (per sample ``[n]``, or ``None``).

    ``estimator``: the surrogate's estimator part; module parameters it reaches are frozen in
    the fit (see :func:`_exclude_shared`).
    """
    if estimator is not None:
        _exclude_shared(sample, estimator)
    fresh, sample._fresh = sample._fresh, {}
    out = sample.baseline_values
    fit_total: Tensor | None = None
    for name, rec in sample.stochastic.items():
        if rec.baseline is None or not rec.is_score or name not in out:
            continue
        pred = fresh.get(name)
        if pred is None or not pred.requires_grad or getattr(rec.baseline, "shared", None):
            pred = rec.baseline.fit_prediction(rec.baseline_inputs, out[name])
        if pred is None:
            continue
        loss = rec.baseline.fit_loss(pred, sample.q_hat(name))
        if loss is not None:
            fit_total = loss if fit_total is None else fit_total + loss
    return fit_total


def _exclude_shared(sample: Sample, estimator: Tensor) -> None:
    """Keep each learned baseline's regression gradient out of the estimator's parameters.

    A baseline that shares a trunk or parameters with the policy would otherwise add its
    regression gradient to the policy's (Theorem 2 asks only that ``b`` not depend on ``v``'s
    sample; the *fit* must not move the estimator's parameters). Found once per baseline: the
    parameters of its module that the estimator's autograd graph reaches are frozen in its fit.
    """
    todo = [
        r.baseline
        for r in sample.stochastic.values()
        if isinstance(r.baseline, LearnedBaseline) and r.baseline.shared is None and r.is_score
    ]
    if not todo:
        return
    used = grad_leaves([estimator]) if estimator.requires_grad else {}
    for base in todo:
        assert isinstance(base, LearnedBaseline)
        base.shared = frozenset(
            k for k, p in base.module.named_parameters() if id(p) in used and p is used[id(p)]
        )


def _check_differentiable(loss: Tensor) -> Tensor:
    if torch.is_grad_enabled() and not loss.requires_grad:
        raise NodeSpecError(
            "the surrogate depends on no tensor that requires grad: no parameter reaches a"
            " log-probability or a cost (set requires_grad=True on the parameters, or compute"
            " it under torch.no_grad() if only its value is wanted)"
        )
    return loss


def surrogate(
    sample: Sample,
    *,
    form: str = "logprob",
    baselines: bool = True,
    fit_baselines: bool = True,
    reduction: str = "mean",
) -> Tensor:
    """Surrogate loss of ``sample`` (see module docstring).

    Args:
        sample: a sampled graph (``Graph.sample`` or a trace).
        form: ``"logprob"`` | ``"ratio"`` | ``"dice"``.
        baselines: subtract the nodes' Theorem-2 baselines (``False``: ignore them).
        fit_baselines: add the learned baselines' squared error onto ``Q̂``, so one
            ``backward()`` also fits the baselines. Its gradient reaches only baseline
            parameters that the estimator does not use (a trunk shared with the policy is left
            to the policy's gradient).
        reduction: ``"mean"`` (weighted by ``sample.weights`` for an enumeration), ``"sum"`` or
            ``"none"`` (per-sample surrogates, shape ``[n]``).

    Returns:
        Scalar (or ``[n]`` for ``reduction="none"``).

    Raises:
        NodeSpecError: a recorded value was modified in place, or (with gradients enabled) the
            surrogate depends on no parameter.
    """
    if form not in FORMS:
        raise NodeSpecError(f"form={form!r} is not allowed; use one of {FORMS}")
    token = CURRENT.set(None)  # the library's own ops: no trace checks (inside a trace too)
    try:
        sample.check_unchanged()
        return _check_differentiable(_surrogate(sample, form, baselines, fit_baselines, reduction))
    finally:
        CURRENT.reset(token)


def _surrogate(
    sample: Sample, form: str, baselines: bool, fit_baselines: bool, reduction: str
) -> Tensor:
    has_b = baselines and any(r.baseline is not None for r in sample.stochastic.values())
    b, _ = baseline_values(sample, fit=False) if has_b else ({}, None)
    per = sample.costs if form != "dice" else torch.zeros_like(sample.costs)  # never in place
    if form == "dice":
        tau: dict[str, Tensor] = {c: torch.zeros_like(per) for c in sample.cost_values}
        for name, rec in sample.stochastic.items():
            if not rec.is_score:
                continue
            assert rec.log_prob is not None
            for c in rec.influenced_costs:
                lp = rec.log_prob
                if c in rec.pooled_costs:  # a batch-level cost: every sample's draw moves it
                    lp = lp.sum().expand_as(per)
                tau[c] = tau[c] + lp  # Σ_{w ≺ c} log p(w | DEPS_w)
            if name in b:
                per = per + (1.0 - magic_box(rec.log_prob)) * b[name]  # baseline, any order
        for c, value in sample.cost_values.items():
            per = per + magic_box(tau[c]) * value  # DiCE: □(τ_c) c  (sec. 5.3.3)
    else:
        for name, rec in sample.stochastic.items():
            if not rec.is_score:
                continue
            assert rec.log_prob is not None
            adv = sample.q_hat(name) - b[name] if name in b else sample.q_hat(name)
            if form == "logprob":
                per = torch.addcmul(per, rec.log_prob, adv)  # per + log p · adv: Corollary 1, Th. 2
            else:
                per = per + torch.exp(rec.log_prob - rec.log_prob.detach()) * adv  # ratio form
    fit = baseline_fit_loss(sample, per) if baselines and fit_baselines and b else None
    if fit is not None:
        per = per + fit
    return sample.check_finite(_reduce(sample, per, reduction))


def mm_bound(old: Sample, new: Sample | None = None, *, reduction: str = "mean") -> Tensor:
    """Eq. (41): an upper bound on ``E_{θ_new}[Σ c]`` from samples drawn at ``θ_old``.

    ``U(θ_new) = mean[Σ_c ĉ + Σ_v log(p(v | ·, θ_new) / p(v | ·, θ_old)) Q̂_v]``
    ≥ ``E_{θ_new}[Σ c]``, with equality at ``θ_new = θ_old``; minimizing it is a
    majorization-minimization step (sec. 5.9).

    Args:
        old: samples drawn at ``θ_old`` (an explicit graph's sample or a trace's
            ``to_sample()``).
        new: the same samples re-evaluated at ``θ_new``; default ``old.replay()`` at the current
            parameter values. For a traced program, re-run it inside
            ``scg.trace(replay=old)`` and pass that trace's ``to_sample()``.
        reduction: ``"mean"`` (the bound) or ``"none"`` (its per-sample terms, ``[n]``).

    Raises:
        MMBoundError: a sampled cost is positive (condition 1) or a cost is deterministically
            influenced by a parameter (condition 2).
    """
    with outside_trace():
        old.check_unchanged()
        if new is not None:
            new.check_unchanged()
        return _mm_bound(old, new, reduction)


def _mm_bound(old: Sample, new: Sample | None, reduction: str) -> Tensor:
    graph = old.graph
    for c, v in old.cost_values.items():
        if bool((v.detach() > 0).any()):
            raise MMBoundError(
                f"MM bound (Eq. 41) refused: cost {c!r} takes the positive value"
                f" {float(v.detach().max()):.4g}; it needs every cost <= 0"
            )
    if graph is not None:
        for theta in graph.parameters():
            bad = [c for c in graph.names(NodeKind.COST) if graph.det_influences(theta, c)]
            if bad:
                raise MMBoundError(
                    f"MM bound (Eq. 41) refused: costs {bad} are deterministically influenced by"
                    f" input {theta!r}; it needs costs that parameters reach only through"
                    " stochastic nodes"
                )
    else:  # a traced program: parameters reach a cost deterministically iff it needs grad
        bad = [c for c, v in old.cost_values.items() if v.requires_grad]
        bad += [f"(pathwise node {k!r})" for k, r in old.stochastic.items() if r.reparam]
        if bad:
            raise MMBoundError(
                f"MM bound (Eq. 41) refused: costs {bad} depend differentiably on parameters; it"
                " needs costs that parameters reach only through stochastic nodes"
            )
        if new is None:
            raise MMBoundError(
                "MM bound of a traced program: pass new=, the program re-run inside"
                " scg.trace(replay=old) at the new parameters"
            )
    if new is None:
        new = old.replay()
    for c, v in new.cost_values.items():
        if v.requires_grad:
            raise MMBoundError(
                f"MM bound (Eq. 41) refused: cost {c!r} depends differentiably on parameters;"
                " it needs costs that parameters reach only through stochastic nodes"
            )
    per = old.costs.detach().clone()
    for name, rec in new.stochastic.items():
        if not rec.is_score:
            continue
        assert rec.log_prob is not None
        old_lp = old.stochastic[name].log_prob
        assert old_lp is not None
        per = per + (rec.log_prob - old_lp.detach()) * old.q_hat(name)  # Eq. (41)
    if reduction == "none":
        return old.check_finite(per, new)
    if reduction != "mean":
        raise NodeSpecError(f"reduction={reduction!r} is not allowed; use 'mean' or 'none'")
    return old.check_finite((old.sample_weights() * per).sum(), new)


def importance_surrogate(old: Sample, new: Sample | None = None) -> Tensor:
    """The ratio form of Corollary 1 evaluated away from the sampling point (cf. Eq. 35).

    ``L(θ) = mean[Σ_w p_θ(ŵ | DEPS_w) / p̂_w · (Q̂_w − b_w) + Σ_c c_θ(DEPS_c)]`` with the samples,
    ``Q̂_w`` and the baselines ``b_w`` of ``old`` held fixed; ``new`` is ``old`` re-evaluated at
    θ (default ``old.replay()``). At θ = θ_old it has the value and gradient of
    ``old.surrogate("ratio")``, so a line search or trust-region step can use it. For a traced
    program pass ``new`` (the program re-run inside ``scg.trace(replay=old)``).
    """
    with outside_trace():
        old.check_unchanged()
        if new is not None:
            new.check_unchanged()
        return _importance_surrogate(old, new)


def _importance_surrogate(old: Sample, new: Sample | None) -> Tensor:
    if new is None and old.graph is None:
        raise NodeSpecError(
            "importance_surrogate of a traced program: pass new=, the program re-run inside"
            " scg.trace(replay=old)"
        )
    if new is None:
        new = old.replay()
    per = new.costs.clone()
    for name, rec in new.stochastic.items():
        if not rec.is_score:
            continue
        old_lp = old.stochastic[name].log_prob
        assert rec.log_prob is not None and old_lp is not None
        adv = old.q_hat(name)
        if name in old.baseline_values:
            adv = adv - old.baseline_values[name]
        per = per + torch.exp(rec.log_prob - old_lp.detach()) * adv  # ratio form, Corollary 1
    return old.check_finite((old.sample_weights() * per).sum(), new)
