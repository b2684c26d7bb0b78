"""docs/architecture.md's three recipes, each done here exactly as the doc says: one new
component in one place (here: this file) plus its registration, and no other edit.

1. A new step rule (a policy-gradient algorithm): a class with ``make_rule`` and
   ``@register``.
2. A new vector-environment backend: a factory with ``@register_backend``.
3. A new network torso: a builder with ``@register_torso``.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import pytest
from torch import nn

import optexp
from optexp.algos.base import REGISTRY, register
from optexp.algos.policy_gradient import PolicyGradientAlgorithm, PolicyGradientOptions
from optexp.algos.problem import FisherOptions
from optexp.algos.steps import FirstOrderRule, StepRule
from optexp.algos.trpo import TrustRegionOptions
from optexp.core.networks import trainable
from optexp.envs.backends import BACKENDS, register_backend
from optexp.envs.cartpole import ContinuousCartPole
from optexp.models.torsos import TORSOS, register_torso

SMALL = {"iters": 2, "steps_per_iter": 200, "num_envs": 2, "progress": False}


def test_recipe_new_step_rule(tmp_path):
    """Plain SGD on the surrogate as a new algorithm: one class, one ``@register`` line; the
    run's config owns the options it names (here existing ones), and ``--algo`` trains it."""

    @register("test-sign")
    class SignGradient(PolicyGradientAlgorithm):
        uses_kl = False
        options = (PolicyGradientOptions,)

        @classmethod
        def make_rule(cls, cfg: Any, policy: nn.Module) -> StepRule:
            rule = FirstOrderRule(params=trainable(policy), optimizer="sgd", lr=1e-3)  # type: ignore[arg-type]
            return rule

    try:
        res = optexp.train(algo="test-sign", out=str(tmp_path / "r"), **SMALL)
        assert len(res.rows) == 2 and res.rows[-1]["env_steps"] == 400
        with pytest.raises(optexp.ConfigError, match=r"--max-kl 0\.02 has no effect"):
            optexp.train(algo="test-sign", max_kl=0.02, out=str(tmp_path / "x"), **SMALL)
    finally:
        del REGISTRY["test-sign"]
    assert TrustRegionOptions and FisherOptions  # the options a trust-region rule would name


def test_recipe_new_vector_env_backend(tmp_path):
    """A backend that builds the cart-pole with a counter of its steps: one factory, one
    ``@register_backend`` line; ``--vec-env`` selects it and the run is the same run."""
    made: list[Any] = []

    @register_backend("test-counting", supports=lambda env_id: None)
    def make(env_id: str, num_envs: int, opts: dict[str, Any]) -> Any:
        env = ContinuousCartPole(num_envs=num_envs, **opts)
        made.append(env)
        return env

    try:
        a = optexp.train(vec_env="test-counting", out=str(tmp_path / "a"), **SMALL)
        b = optexp.train(out=str(tmp_path / "b"), **SMALL)
        assert made, "the registered backend was not used"
        strip = lambda rows: [{k: v for k, v in r.items() if "time" not in k} for r in rows]
        drop = ("steps_per_second",)
        assert [{k: v for k, v in r.items() if k not in drop} for r in strip(a.rows)] == [
            {k: v for k, v in r.items() if k not in drop} for r in strip(b.rows)
        ]
    finally:
        del BACKENDS["test-counting"]


def test_recipe_new_torso(tmp_path):
    """A torso with a ReLU MLP: one builder, one ``@register_torso`` line; ``--policy-torso``
    and ``--vf-torso`` select it."""

    @register_torso("test-relu")
    def relu(obs_shape: tuple[int, ...], hidden: Sequence[int]) -> tuple[list[nn.Module], int]:
        sizes = [int(np.prod(obs_shape)), *hidden]
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Flatten(), nn.Linear(a, b), nn.ReLU()] if a == sizes[0] else [
                nn.Linear(a, b), nn.ReLU()
            ]  # fmt: skip
        return layers, sizes[-1]

    try:
        res = optexp.train(
            policy_torso="test-relu",
            vf_torso="test-relu",
            policy_hidden=(8,),
            out=str(tmp_path / "r"),
            **SMALL,
        )
        agent = optexp.load(res.run_dir)
        assert any(isinstance(m, nn.ReLU) for m in agent.net.modules())
    finally:
        del TORSOS["test-relu"]
