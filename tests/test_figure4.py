"""optexp reproduce figure4 at a CI size: the grid, its resume, the plot and the table."""

import json

import pytest

from optexp.experiments import figure4
from optexp.experiments.grid import DONE, cell_status


@pytest.fixture
def tiny(monkeypatch):
    small = {"iters": 2, "steps": 500, "envs": 5, "trunk": 40, "q": 40, "pop": 4}
    monkeypatch.setitem(figure4.SCALES, "small", {t: dict(small) for t in figure4.TASKS})


def test_figure4_grid_resumes_and_writes_plot_and_table(tmp_path, tiny):
    kw = {"out": tmp_path, "seeds": 2, "tasks": ("cartpole",), "workers": 1, "log": lambda m: None}
    settings = ("trpo", "vine", "npg", "max-kl", "cem")
    paths = figure4.reproduce(settings=settings, **kw)
    grid = figure4.cells(scale="small", seeds=2, tasks=("cartpole",), settings=settings)
    names = {c.setting for c in grid}
    assert names == {"trpo", "vine", "max-kl", "cem"} | {f"npg-{s:g}" for s in figure4.NPG_STEPS}
    assert all(cell_status(c, tmp_path) == "done" for c in grid)
    table = paths["table"].read_text()
    for s in names:
        assert f"| cartpole | {s} | 2 |" in table
    assert "cartpole: best natural-gradient step" in table
    assert paths["plot"].stat().st_size > 10_000
    # a second run skips every finished cell; a removed cell alone runs again
    before = [(c.folder(tmp_path) / DONE).stat().st_mtime_ns for c in grid]
    victim = grid[0]
    (victim.folder(tmp_path) / DONE).unlink()
    figure4.reproduce(settings=settings, **kw)
    for c, t in zip(grid, before, strict=True):
        now = (c.folder(tmp_path) / DONE).stat().st_mtime_ns
        assert (now != t) == (c is victim), c.folder(tmp_path)
    summary = json.loads(paths["json"].read_text())
    assert len(summary["cartpole/trpo"]) == 2


def test_max_kl_is_cart_pole_only_and_settings_are_checked():
    assert "max-kl" not in figure4.expand_settings(figure4.SETTINGS, "hopper")
    with pytest.raises(ValueError, match="unknown Figure 4 task"):
        figure4.cells(tasks=("pong",))
    with pytest.raises(ValueError, match="max-kl runs on the cart-pole only"):
        figure4.cells(tasks=("hopper",), settings=("max-kl",))
    cfg = figure4.setting_config("hopper", "vine", "thesis")
    assert cfg["vine_rollout_len"] == 100 and cfg["vine_q_values"] == 2500
    assert cfg["policy_hidden"] == (50,) and cfg["num_envs"] == 16
