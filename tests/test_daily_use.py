"""Small mismatches of daily use (issue 23, item 9)."""

from __future__ import annotations

import math

import optexp
from optexp.algos.base import PolicyGradientCounters, PopulationStats
from optexp.algos.steps import PolicyStepStats
from optexp.data import EpisodeStats, columns_of
from optexp.models.values import ValueFitStats
from optexp.run.logger import RunProgress, StageTimes


def _console(*records: type) -> list[str]:
    return [c.console[0] for c in columns_of(RunProgress, *records, StageTimes) if c.console]


def test_console_shows_the_population_methods_own_columns(tmp_path, capsys):
    optexp.train(
        out=str(tmp_path / "cem"), algo="cem", population=4, iters=2, num_envs=2, progress=True,
    )  # fmt: skip
    head = next(ln for ln in capsys.readouterr().out.splitlines() if ln.lstrip().startswith("iter"))
    assert head.split() == _console(EpisodeStats, PopulationStats)
    assert {"best", "elite", "sigma"} <= set(head.split()) and "kl" not in head.split()
    optexp.train(out=str(tmp_path / "trpo"), iters=1, steps_per_iter=200, num_envs=2)
    head = next(ln for ln in capsys.readouterr().out.splitlines() if ln.lstrip().startswith("iter"))
    assert head.split() == _console(
        EpisodeStats, PolicyStepStats, PolicyGradientCounters, ValueFitStats
    )
    assert "best" not in head.split() and "kl" in head.split()


def test_npg_logs_no_line_search(tmp_path):
    res = optexp.train(out=str(tmp_path / "r"), algo="npg", iters=1, steps_per_iter=200,
                       num_envs=2, progress=False)  # fmt: skip
    assert math.isnan(res.rows[0]["line_search_steps"])
    assert res.rows[0]["step_fraction"] == 1.0 and res.rows[0]["step_accepted"] == 1.0
