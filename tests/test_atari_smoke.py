"""CI-sized Pong smoke runs (sec. 3.8.2): two short iterations of single path and of vine write
their rows and resume bit for bit (the emulators' episodes in progress are replayed)."""

from __future__ import annotations

import math

import pytest
import torch

pytest.importorskip("ale_py")
pytest.importorskip("cv2")

import optexp
from optexp.experiments import table1
from optexp.run.checkpoint import load_latest

TIMING = {"wall_time", "time_sampling", "time_policy", "time_value", "steps_per_second"}
TINY = {
    "single_path": {"steps_per_iter": 128, "num_envs": 4},
    "vine": {"num_envs": 2, "vine_trunk_len": 24, "vine_q_values": 16, "vine_rollout_len": 6},
}


def _strip(rows):
    from optexp.run.logger import is_timing

    return [{k: v for k, v in r.items() if k not in TIMING and not is_timing(k)} for r in rows]


@pytest.mark.parametrize("sampling", ["single_path", "vine"])
def test_pong_two_iterations_resume_bit_for_bit(tmp_path, sampling):
    kw = {"env": "pong", "sampling": sampling, "progress": False, **TINY[sampling]}
    full = optexp.train(out=str(tmp_path / "full"), iters=2, **kw)
    assert len(full.rows) == 2
    for r in full.rows:
        assert r["env_steps"] > 0 and math.isfinite(r["kl"]) and math.isfinite(r["entropy"])
    optexp.train(out=str(tmp_path / "part"), iters=1, **kw)
    resumed = optexp.train(resume=tmp_path / "part", iters=2, progress=False)
    assert _strip(resumed.rows) == _strip(full.rows)
    p1 = load_latest(tmp_path / "full").state["components"]["policy"]
    p2 = load_latest(tmp_path / "part").state["components"]["policy"]
    for k in p1:
        assert torch.equal(p1[k], p2[k])


def test_table1_grid_configs_and_markdown():
    grid = table1.cells(games=("pong", "qbert"), steps=25_000)
    assert [(c.task, c.setting) for c in grid] == [
        ("pong", "single-path"),
        ("pong", "vine"),
        ("qbert", "single-path"),
        ("qbert", "vine"),
    ]
    sp = grid[0].config
    assert sp["env"] == "ALE/Pong-v5" and sp["iters"] == 3  # ⌈25,000 / 10,000⌉
    thesis = table1.run_config("pong", "single-path", "thesis")
    assert thesis["steps_per_iter"] == 100_000 and thesis["iters"] == 500  # Table 3
    assert table1._vine_steps_per_iter(table1.run_config("pong", "vine", "thesis")) == 396_000
    with pytest.raises(ValueError, match="unknown Table 1 game"):
        table1.run_config("tetris", "vine", "small")
    rows = [{"env_steps": 100.0, "time_sampling": 1.0, "time_policy": 0.5, "time_value": 0.5}]
    groups = {("pong", "single-path"): [{"seed": 0, "final_return": -20.0, "env_steps": 100.0,
                                         "rows": rows}]}  # fmt: skip
    md = table1.table_markdown(groups, ("pong",), ("single-path",))
    assert "| TRPO - single path (thesis) | 20.9 |" in md
    assert "| baselines trpo_mpi, 10M agent steps | 2.8 |" in md
    assert "| optexp TRPO - single-path | -20.0 (1 seed, 100 steps) |" in md
    assert "sampling 100 steps/s, update 100 steps/s" in md
