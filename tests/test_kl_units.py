"""``kl_units=per_factor``: TRPO's δ and damping on the KL divided by |A| (SB3-contrib's units).

Stable-Baselines3-contrib's TRPO takes ``kl_divergence`` of torch ``Normal`` distributions (no
``Independent``) and averages it over the batch *and* the action dimensions; its ``target_kl``
and ``cg_damping`` are therefore δ·|A| and damping·|A| on the thesis's summed KL (Eq. 14).
"""

from __future__ import annotations

import pytest
import torch
from torch.distributions import Normal, kl_divergence

from optexp.algos import get_algorithm
from optexp.config import make_config
from optexp.core.distributions import DiagGaussian
from optexp.envs.make import make_env
from optexp.errors import ConfigError
from optexp.models.policies import (
    CategoricalPolicy,
    FactoredCategoricalPolicy,
    GaussianPolicy,
    action_factors,
)
from optexp.run.build import build_algorithm


def test_action_factors() -> None:
    assert action_factors(GaussianPolicy(obs_dim=3, act_dim=5, hidden=(4,))) == 5
    assert action_factors(CategoricalPolicy(obs_dim=3, n=6, hidden=(4,))) == 1
    assert action_factors(FactoredCategoricalPolicy(obs_dim=3, sizes=(3, 3, 2), hidden=(4,))) == 3
    with pytest.raises(TypeError, match="unknown policy type Linear"):
        action_factors(torch.nn.Linear(2, 2))
    trpo = get_algorithm("trpo")
    cfg = make_config({"kl_units": "per_factor"})
    with pytest.raises(ConfigError, match=r"kl_units=per_factor: .*Linear; use --kl-units sum"):
        trpo.kl_scale(cfg, torch.nn.Linear(2, 2))
    assert trpo.kl_scale(make_config({}), torch.nn.Linear(2, 2)) == 1.0  # sum: never asks


def test_per_factor_kl_is_sb3_contribs_kl() -> None:
    """The summed KL over |A| equals torch's elementwise Normal KL averaged over the action
    dimensions, which is what SB3-contrib's line search and Hessian read (closed form both)."""
    torch.manual_seed(0)
    m0, m1 = torch.randn(7, 4), torch.randn(7, 4)
    s0, s1 = 0.3 * torch.randn(4), 0.3 * torch.randn(4)
    ours = DiagGaussian(m1, s1).kl(DiagGaussian(m0, s0))  # [7], summed over the 4 dimensions
    sb3 = kl_divergence(Normal(m1, s1.exp()), Normal(m0, s0.exp()))  # [7, 4]
    torch.testing.assert_close(ours.mean() / 4, sb3.mean())


def _built(**kw: object):  # type: ignore[no-untyped-def]
    cfg = make_config(
        {
            "env": "Reacher-v5",  # |A| = 2
            "steps_per_iter": 200,
            "num_envs": 2,
            "progress": False,
            "fvp_subsample": 1.0,
            "vec_env": "gymnasium",
            **kw,
        }
    )
    torch.manual_seed(cfg.seed)
    return build_algorithm(
        cfg, make_env(cfg.env, cfg.num_envs, seed=cfg.seed, backend="gymnasium")
    )[0]


def test_per_factor_scales_delta_and_damping_by_the_action_dimension() -> None:
    plain = _built(max_kl=0.01, cg_damping=0.1, kl_units="sum")  # MuJoCo's default is per_factor
    per = _built(max_kl=0.01, cg_damping=0.1, kl_units="per_factor")
    assert plain.rule.max_kl == pytest.approx(0.01) and plain.damping == pytest.approx(0.1)
    assert per.rule.max_kl == pytest.approx(0.02) and per.damping == pytest.approx(0.2)
    # npg's fixed step has no trust region: the option is TRPO's, and npg's damping is its own
    assert get_algorithm("npg").damping_for(make_config({"algo": "npg"}), None) == pytest.approx(
        0.1
    )


def test_per_factor_step_equals_the_scaled_sum_step_bit_for_bit() -> None:
    """One iteration with ``per_factor`` moves the policy exactly as ``sum`` with δ·|A| and
    damping·|A| given by hand, and logs δ·|A| as its kl_limit."""
    a = _built(max_kl=0.01, cg_damping=0.1, kl_units="per_factor")
    b = _built(max_kl=0.02, cg_damping=0.2, kl_units="sum")
    c = _built(max_kl=0.01, cg_damping=0.1, kl_units="sum")
    sa, sb = a.iteration(), b.iteration()
    c.iteration()
    pa, pb, pc = (torch.cat([p.flatten() for p in x.policy.parameters()]) for x in (a, b, c))
    assert torch.equal(pa, pb)
    assert not torch.equal(pa, pc)  # the scaling changes the step
    assert sa.policy.kl_limit == pytest.approx(0.02) == sb.policy.kl_limit
    assert sa.policy.kl == sb.policy.kl and sa.policy.kl > 0.01  # beyond the plain δ
