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
    assert len(summary["cartpole/trpo"]["budget_return"]) == 2
    # equal budgets: the single-path methods and cem take iters × steps (cem: at least, it
    # stops after the iteration that reaches them); the table states the steps used
    b = figure4.budget("cartpole", "small")
    assert summary["cartpole/trpo"]["env_steps"] == [b, b]
    cem = summary["cartpole/cem"]["env_steps"]
    assert all(b <= x < b + 4 * 1000 for x in cem), cem  # population 4, episodes ≤ 1000 steps
    assert "| env steps used | median KL per step |" in table
    assert all(k is None for k in summary["cartpole/cem"]["median_kl"])
    assert all(0 < k < 1 for k in summary["cartpole/trpo"]["median_kl"])


def test_max_kl_is_cart_pole_only_and_settings_are_checked():
    assert "max-kl" not in figure4.expand_settings(figure4.SETTINGS, "hopper")
    with pytest.raises(ValueError, match="unknown Figure 4 task"):
        figure4.cells(tasks=("pong",))
    with pytest.raises(ValueError, match="max-kl runs on the cart-pole only"):
        figure4.cells(tasks=("hopper",), settings=("max-kl",))
    cfg = figure4.setting_config("hopper", "vine", "thesis")
    assert cfg["vine_rollout_len"] == 100 and cfg["vine_q_values"] == 2500
    assert cfg["policy_hidden"] == (50,) and cfg["num_envs"] == 16


def test_chapter3_setup_is_the_default_and_gae_a_labelled_row():
    assert "trpo-gae" in figure4.SETTINGS and "trpo-time" not in figure4.SETTINGS
    ch3 = {"advantage": "returns", "baseline": "none", "normalize_advantages": False}
    for s in ("trpo", "npg-0.1", "empirical", "max-kl"):
        cfg = figure4.setting_config("cartpole", s, "small")
        assert {k: cfg[k] for k in ch3} == ch3, s
    gae = figure4.setting_config("hopper", "trpo-gae", "small")
    assert not set(ch3) & set(gae) and gae["lam"] == 0.97  # the library's GAE defaults
    assert figure4.setting_config("cartpole", "trpo-time", "small")["baseline"] == "time"
    vf = figure4.setting_config("cartpole", "trpo-vf", "small")
    assert (vf["baseline"], vf["vf_target"]) == ("value_function", "monte_carlo")


@pytest.mark.parametrize("task", figure4.TASKS)
@pytest.mark.parametrize("scale", list(figure4.SCALES))
def test_population_methods_get_the_single_path_budget(task, scale):
    trpo = figure4.setting_config(task, "trpo", scale)
    b = trpo["iters"] * trpo["steps_per_iter"]
    assert figure4.budget(task, scale) == b
    for s in ("cem", "cma"):
        cfg = figure4.setting_config(task, s, scale)
        # the step budget stops the run; the iteration cap cannot (≥ 1 step per candidate)
        assert cfg["max_env_steps"] == b and cfg["iters"] * cfg["population"] >= b
    # [SL06]'s extra noise ends within the run: after half the budget
    assert figure4.setting_config(task, "cem", scale)["cem_extra_decay_steps"] == b // 2


def test_run_figures_reads_steps_kl_and_the_last_tenth_of_the_budget():
    rows = [
        {"env_steps": 100 * (i + 1), "kl": k, "return_mean": float(i)}
        for i, k in enumerate([0.1, 0.3, 0.2, float("nan"), 0.5, 0.4, 0.6, 0.7, 0.8, 0.9, 1.0])
    ]
    f = figure4.run_figures({"rows": rows, "final_return": -1.0})
    assert f["env_steps"] == 1100
    assert f["median_kl"] == pytest.approx(0.55)  # median of the 10 finite values
    assert f["budget_return"] == 9.5  # the rows at 1000 and 1100 > 0.9 · 1100 = 990
