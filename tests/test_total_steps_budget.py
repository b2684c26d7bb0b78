"""``--total-steps`` is exact for every algorithm (issue #18): the steps used are at most the
budget and within one iteration's maximum of it. Each sampler declares the most steps one
iteration can take; the trainer never starts an iteration that could pass the budget."""

from __future__ import annotations

import pytest

import optexp

SMALL = {"num_envs": 2, "progress": False, "env_kwargs": {"max_steps": 50}}
CASES = {
    # (overrides, the most steps one iteration takes)
    "trpo": ({"algo": "trpo", "steps_per_iter": 200}, 200),
    "vine": (
        {
            "algo": "trpo",
            "sampling": "vine",
            "vine_trunk_len": 20,
            "vine_q_values": 8,
            "vine_rollout_len": 10,
            "vine_branch_envs": 8,
        },
        20 * 2 + 2 * 4 * 10,  # trunk T·N + n_states·K·H
    ),
    "cem": ({"algo": "cem", "population": 3}, 3 * 50),  # population × the time limit
    "cma": ({"algo": "cma", "population": 3}, 3 * 50),
}


@pytest.mark.parametrize("name", list(CASES))
@pytest.mark.parametrize("budget", [1000, 1130])
def test_total_steps_is_never_passed_and_nearly_used(tmp_path, name, budget):
    kw, per_iter = CASES[name]
    res = optexp.train(out=str(tmp_path / "r"), total_steps=budget, **SMALL, **kw)
    used = int(res.rows[-1]["env_steps"])
    assert used <= budget, (used, budget)
    assert budget - used < per_iter, (used, budget, per_iter)


def test_single_path_budget_is_whole_batches(tmp_path):
    res = optexp.train(out=str(tmp_path / "r"), total_steps=1130, steps_per_iter=200, **SMALL)
    assert [int(r["env_steps"]) for r in res.rows] == [200, 400, 600, 800, 1000]
