"""Every named preset loads and validates; Table 2's values are what the thesis lists."""

import pytest

from optexp.config import make_config, named_presets


@pytest.mark.parametrize("name", sorted(named_presets()))
def test_preset_loads(name):
    cfg = make_config(config_file=name)
    assert cfg.env


@pytest.mark.parametrize(
    "name,hidden,H,q",
    [("swimmer", (30,), 50, 500), ("hopper", (50,), 100, 2500), ("walker", (50,), 100, 2500)],
)
def test_table2_values(name, hidden, H, q):
    sp = make_config(config_file=f"thesis-{name}")
    vine = make_config(config_file=f"thesis-{name}-vine")
    assert sp.policy_hidden == vine.policy_hidden == hidden
    assert sp.max_kl == vine.max_kl == 0.01 and sp.gamma == 0.99 and sp.iters == 200
    assert sp.steps_per_iter == (50_000 if name == "swimmer" else 1_000_000)
    assert vine.sampling == "vine" and vine.vine_rollout_len == H and vine.vine_q_values == q
    assert vine.vine_actions_per_state == 4 and vine.num_envs == 16
    assert vine.vine_trunk_len == 1000
