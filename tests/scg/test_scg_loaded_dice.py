"""Loaded DiCE (beyond the thesis): exact identities and exact expectations on a tiny MDP."""

from __future__ import annotations

import itertools

import pytest
import torch
from scg_cases import D

from optexp import scg

# Two steps, two actions; s_0 = 0, s_1 = 1 + a_0; θ[s, a] are the policy logits.
R0 = torch.tensor([0.3, -1.0], dtype=D)  # c_0(a_0)
R1 = torch.tensor([[1.0, -0.5], [2.0, 0.4]], dtype=D)  # c_1(a_0, a_1)
B = torch.tensor([[0.7, 0.7], [-0.4, 1.3]], dtype=D)  # b_0 = B[0, 0]; b_1(s_1) = B[1, a_0]


def _trajectories(theta: torch.Tensor):  # type: ignore[no-untyped-def]
    """All 4 trajectories: log π [2, 4], costs [2, 4], baselines [2, 4], probabilities [4]."""
    a = torch.tensor(list(itertools.product((0, 1), repeat=2)))  # [4, 2]
    logp = torch.log_softmax(theta, -1)
    lp = torch.stack([logp[0, a[:, 0]], logp[1 + a[:, 0], a[:, 1]]])
    costs = torch.stack([R0[a[:, 0]], R1[a[:, 0], a[:, 1]]])
    base = torch.stack([B[0, 0].expand(4), B[1, a[:, 0]]])
    return lp, costs, base, lp.sum(0).exp()


def _exact(theta: torch.Tensor) -> torch.Tensor:
    lp, costs, _, _ = _trajectories(theta)
    return (lp.sum(0).exp() * costs.sum(0)).sum()


def _hessian_of(loss_fn, theta0: torch.Tensor) -> torch.Tensor:  # type: ignore[no-untyped-def]
    th = theta0.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(loss_fn(th), th, create_graph=True)
    rows = [torch.autograd.grad(gi, th, retain_graph=True)[0].reshape(-1) for gi in g.reshape(-1)]
    return torch.stack(rows)


THETA = torch.tensor([[0.2, -0.3], [0.5, 0.1], [-0.7, 0.4]], dtype=D)


def _expected(lam: float, baselines: bool):  # type: ignore[no-untyped-def]
    def loss(th: torch.Tensor) -> torch.Tensor:
        lp, costs, base, p = _trajectories(th)
        return scg.loaded_dice(
            lp, costs, lam=lam, baselines=base if baselines else None, weights=p.detach()
        )

    return loss


@pytest.mark.parametrize("baselines", [False, True])
def test_lambda_one_is_exact_to_second_order(baselines: bool) -> None:
    exact_h = torch.autograd.functional.hessian(_exact, THETA).reshape(6, 6)
    exact_g = torch.autograd.functional.jacobian(_exact, THETA).reshape(6)
    th = THETA.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(_expected(1.0, baselines)(th), th)
    torch.testing.assert_close(g.reshape(6), exact_g, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(
        _hessian_of(_expected(1.0, baselines), THETA), exact_h, rtol=1e-10, atol=1e-12
    )


def test_lambda_below_one_keeps_the_gradient_but_biases_the_hessian() -> None:
    exact_h = torch.autograd.functional.hessian(_exact, THETA).reshape(6, 6)
    exact_g = torch.autograd.functional.jacobian(_exact, THETA).reshape(6)
    for lam in (0.0, 0.5):
        th = THETA.clone().requires_grad_(True)
        (g,) = torch.autograd.grad(_expected(lam, True)(th), th)
        torch.testing.assert_close(g.reshape(6), exact_g, rtol=1e-10, atol=1e-12)
        err = (_hessian_of(_expected(lam, True), THETA) - exact_h).abs().max()
        assert err > 1e-2, (lam, err)


def test_lambda_one_without_baseline_equals_plain_dice_per_batch() -> None:
    # Same sampled trajectories: Loaded DiCE (λ = 1, b = 0) and Σ_t □(τ_t) c_t have the same
    # first and second derivatives, sample by sample.
    gen = torch.Generator().manual_seed(0)
    th = torch.randn(3, 2, generator=gen, dtype=D).requires_grad_(True)
    logp = torch.log_softmax(th, -1)
    a0 = torch.multinomial(logp[0].detach().exp(), 64, replacement=True, generator=gen)
    a1 = torch.stack(
        [torch.multinomial(logp[1 + int(a)].detach().exp(), 1, generator=gen)[0] for a in a0]
    )
    lp = torch.stack([logp[0, a0], logp[1 + a0, a1]])
    costs = torch.stack([R0[a0], R1[a0, a1]])
    tau = lp.cumsum(0)
    plain = (scg.magic_box(tau) * costs).sum(0).mean()
    loaded = scg.loaded_dice(lp, costs, lam=1.0)
    v = torch.randn(3, 2, generator=gen, dtype=D)
    hv = []
    for loss in (plain, loaded):
        (g,) = torch.autograd.grad(loss, th, create_graph=True)
        (h,) = torch.autograd.grad((g * v).sum(), th, retain_graph=True)
        hv.append((g.detach(), h))
    torch.testing.assert_close(hv[1][0], hv[0][0], rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(hv[1][1], hv[0][1], rtol=1e-12, atol=1e-12)


def test_reward_to_go_and_errors() -> None:
    c = torch.tensor([[1.0], [2.0], [4.0]], dtype=D)
    torch.testing.assert_close(
        scg.reward_to_go(c, 0.5), torch.tensor([[3.0], [4.0], [4.0]], dtype=D)
    )
    with pytest.raises(scg.NodeSpecError, match=r"lam=1\.5 is not allowed"):
        scg.loaded_dice(c, c, lam=1.5)
    with pytest.raises(scg.NodeSpecError, match=r"one shape \[T, n\]"):
        scg.loaded_dice(c, c[:2])


def test_trajectory_of_a_traced_program_feeds_loaded_dice() -> None:
    # The two-step MDP written with scg.trace(): trajectory() gives the tensors _trajectories
    # builds by hand, so the Loaded-DiCE HVP of the traced program matches the direct one.
    th = THETA.clone().requires_grad_(True)
    base = scg.RunningAverage()
    base.value = 0.6
    torch.manual_seed(0)
    with scg.trace() as t:
        logits = th
        a0 = scg.sample("a0", torch.distributions.Categorical(logits=logits[0].expand(32, 2)))
        scg.cost("c0", R0[a0])
        a1 = scg.sample("a1", torch.distributions.Categorical(logits=logits[1 + a0]), baseline=base)
        scg.cost("c1", R1[a0, a1])
    smp = t.to_sample()
    lp, cs, b = scg.trajectory(smp, ["a0", "a1"], ["c0", "c1"])
    assert b is not None
    torch.testing.assert_close(b[1], torch.full((32,), 0.6, dtype=D))
    torch.testing.assert_close(b[0], torch.zeros(32, dtype=D))
    logp = torch.log_softmax(th, -1)
    lp_ref = torch.stack(
        [logp[0, a0.as_subclass(torch.Tensor)], logp[1 + a0, a1].as_subclass(torch.Tensor)]
    )
    torch.testing.assert_close(lp, lp_ref)
    torch.testing.assert_close(cs, torch.stack([R0[a0], R1[a0, a1]]).as_subclass(torch.Tensor))
    with pytest.raises(scg.NodeSpecError, match="one cost per action"):
        scg.trajectory(smp, ["a0"], ["c0", "c1"])
    with pytest.raises(scg.NodeSpecError, match="'c0' is not a score-function site"):
        scg.trajectory(smp, ["c0", "a1"], ["c0", "c1"])
