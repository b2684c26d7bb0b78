"""``optexp reproduce figure8/9/10`` at CI size: the grid, the resume, the heat map's row, plots.

These check the machinery, not the learning outcome (BENCHMARKS.md records that).
"""

import json

import numpy as np
import pytest

from optexp.cli import main
from optexp.experiments import figure8, figure9, grid
from optexp.run.logger import read_progress

TINY8 = ["--seeds", "2", "--iters", "2", "--gammas", "0.9", "--lams", "0,1", "--envs", "2",
         "--steps", "100", "--workers", "1"]  # fmt: skip


def _count_cells(monkeypatch):
    calls = []
    real = grid.run_cell

    def spy(cell, out):
        calls.append((cell.setting, cell.seed))
        return real(cell, out)

    monkeypatch.setattr(grid, "run_cell", spy)
    return calls


def test_figure8_grid_resume_and_plots(tmp_path, monkeypatch, capsys):
    out = tmp_path / "f8"
    calls = _count_cells(monkeypatch)
    main(["reproduce", "figure8", *TINY8, "--out", str(out)])
    # γ = 0.99 is always in the grid (the curves); 2 γ × 2 λ × 2 seeds, and No VF's 2 seeds
    want = {(f"g{g}-l{lm}", s) for g in ("0.9", "0.99") for lm in ("0", "1") for s in (0, 1)}
    want |= {("no-vf", 0), ("no-vf", 1)}
    assert set(calls) == want and len(calls) == 10
    for setting, s in want - {("no-vf", 0), ("no-vf", 1)}:
        d = out / "cartpole" / setting / f"s{s}"
        assert (d / "done.json").is_file()
        assert len(read_progress(d / "run" / "progress.csv")) == 3  # iters + 1 rows
    for name in ("figure8-curves.png", "figure8-heatmap.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # the heat map is the return at row `iters` (the policy after 2 updates), seed mean
    summary = json.loads((out / "summary.json").read_text())
    assert summary["gammas"] == [0.9, 0.99] and summary["lams"] == [0.0, 1.0]
    for i, g in enumerate(("0.9", "0.99")):
        for j, lm in enumerate(("0", "1")):
            rows = [read_progress(out / "cartpole" / f"g{g}-l{lm}" / f"s{s}" / "run" /
                                  "progress.csv") for s in (0, 1)]  # fmt: skip
            assert summary["mean"][i][j] == pytest.approx(
                np.mean([r[2]["return_mean"] for r in rows])
            )
    assert "| 0.99 |" in (out / "summary.md").read_text()
    nv = [read_progress(out / "cartpole" / "no-vf" / f"s{s}" / "run" / "progress.csv")
          for s in (0, 1)]  # fmt: skip
    assert summary["no_vf"] == [r[2]["return_mean"] for r in nv]
    assert "No VF (sec. 4.6.3's time-dependent baseline" in (out / "summary.md").read_text()
    # a second run skips every finished cell; a cell whose done.json is gone is rerun alone
    calls.clear()
    main(["reproduce", "figure8", *TINY8, "--out", str(out)])
    assert calls == []
    (out / "cartpole" / "g0.9-l1" / "s1" / "done.json").unlink()
    main(["reproduce", "figure8", *TINY8, "--out", str(out)])
    assert calls == [("g0.9-l1", 1)]


def test_figure8_default_grid():
    cells = figure8.cells()
    assert len(cells) == (len(figure8.GAMMAS) * len(figure8.LAMBDAS) + 1) * 5  # + No VF
    nv = [c.config for c in cells if c.setting == "no-vf"]
    assert len(nv) == 5 and nv[0]["baseline"] == "time" and nv[0]["gamma"] == 0.99
    curve = {c.config["lam"] for c in cells if c.config["gamma"] == 0.99}
    assert curve == set(figure8.LAMBDAS) == {0, 0.5, 0.8, 0.9, 0.92, 0.96, 0.98, 0.99, 1}
    c = cells[0].config
    assert (c["iters"], c["steps_per_iter"], c["policy_hidden"], c["vf_hidden"]) == (
        21, 5000, (), (20,),
    )  # fmt: skip
    assert len(figure8.cells(scale="thesis")) == len(cells) // 5 * 21
    assert len(figure8.cells(no_vf=False)) == len(cells) - 5


def test_figure9_and_10_settings():
    thesis = {c.task: c.config for c in figure9.cells(figure="figure9", scale="thesis")}
    assert thesis["biped"]["steps_per_iter"] == 50_000
    assert thesis["quadruped"]["steps_per_iter"] == 200_000
    (standup,) = {c.task for c in figure9.cells(figure="figure10")}
    assert standup == "standup"
    by = {c.setting: c.config for c in figure9.cells(figure="figure10", scale="thesis")}
    assert by["no-vf"]["baseline"] == "time"
    assert [by[s]["lam"] for s in ("lam-0", "lam-0.96", "lam-1")] == [0.0, 0.96, 1.0]
    assert all(c["gamma"] == 0.995 and c["vf_hidden"] == (100, 50, 25) for c in by.values())
    assert all(c["steps_per_iter"] // c["num_envs"] >= 2000 for c in by.values())


def test_figure9_thesis_scale_starts_with_a_tiny_override(tmp_path, capsys):
    out = tmp_path / "f9"
    main(["reproduce", "figure9", "--scale", "thesis", "--tasks", "biped", "--algos",
          "lam-0.96,no-vf", "--seeds", "1", "--iters", "1", "--steps", "300", "--workers", "1",
          "--out", str(out)])  # fmt: skip
    for s in ("lam-0.96", "no-vf"):
        done = json.loads((out / "biped" / s / "s0" / "done.json").read_text())
        assert done["iterations"] == 1 and done["env_steps"] == 300
    assert (out / "figure9.png").is_file()


@pytest.mark.parametrize(
    ("argv", "msg"),
    [
        (["figure4", "--gammas", "0.9"], "--gammas does not apply to figure4"),
        (["figure9", "--tasks", "standup"], "unknown figure9 task 'standup': use biped, quadruped"),
        (["figure10", "--algos", "lam-0.5"], "unknown figure10 setting 'lam-0.5'"),
        (["figure8", "--envs", "3", "--steps", "100"], "cannot be split over 3"),
        (["figure8", "--scale", "medium"], "--scale medium is for figure4 only"),
        (["figure4", "--vf-target", "td_lambda"], "--vf-target does not apply to figure4"),
    ],
)
def test_reproduce_bad_flags_are_one_line(argv, msg, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["reproduce", *argv, "--out", str(tmp_path / "x")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert msg in err and len(err.splitlines()) == 1


def test_value_targets_are_eq32_by_default_and_td_lambda_a_variant(tmp_path):
    """Figures 8-10 fit V to Eq. (32)'s Monte Carlo returns; TD(λ) is the labelled variant."""
    grid, td8 = figure8.cells(no_vf=False), figure8.cells(vf_target="td_lambda", no_vf=False)
    assert {c.config["vf_target"] for c in grid} == {"monte_carlo"}
    assert {c.config["vf_target"] for c in td8} == {"td_lambda"}
    with pytest.raises(ValueError, match="unknown vf_target 'mc'"):
        figure8.cells(vf_target="mc")
    by = {c.setting: c.config for c in figure9.cells(figure="figure9")}
    assert {by[s]["vf_target"] for s in ("lam-0", "lam-0.96", "lam-1")} == {"monte_carlo"}
    td = {c.setting: c.config for c in figure9.cells(figure="figure10", vf_target="td_lambda")}
    assert td["lam-0"]["vf_target"] == "td_lambda" and "vf_target" not in td["no-vf"]
    out = tmp_path / "f8"
    main(["reproduce", "figure8", *TINY8, "--vf-target", "td_lambda", "--out", str(out)])
    assert "TD(λ) V targets" in (out / "summary.md").read_text()
    cfg = json.loads((out / "cartpole" / "g0.9-l0" / "s0" / "run" / "config.json").read_text())
    assert cfg["vf_target"] == "td_lambda"
