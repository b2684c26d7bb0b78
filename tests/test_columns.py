"""progress.csv's columns come from the statistics records (issue 18, item 4): each record's
fields, declared with ``optexp.data.stat``, are its columns; the logger reads the run's
algorithm's ``stats_types``. A new step rule's figures need no edit in the logger or the tests."""

from __future__ import annotations

import csv
import dataclasses
import math
from dataclasses import dataclass

import pytest

import optexp
from optexp.algos.base import REGISTRY, register
from optexp.algos.steps import PolicyStepStats, TrustRegionRule
from optexp.algos.trpo import TRPO
from optexp.data import EpisodeStats, columns_of, stat
from optexp.run.logger import RunLogger, RunProgress, StageTimes, columns_for

SMALL = {"steps_per_iter": 200, "num_envs": 2, "progress": False}


def _header(path) -> list[str]:
    with open(path, newline="") as f:
        return next(csv.reader(f))


def test_time_fvp_setup_is_a_column(tmp_path):
    """The step rule's record has it, so TRPO's progress.csv has it (it was dropped before)."""
    res = optexp.train(out=str(tmp_path / "r"), iters=2, **SMALL)
    header = _header(tmp_path / "r" / "progress.csv")
    want = [f.name for f in dataclasses.fields(PolicyStepStats)]
    assert "time_fvp_setup" in want
    assert [c for c in header if c in want] == want
    assert all(r["time_fvp_setup"] > 0 for r in res.rows)


def test_population_methods_log_their_own_columns(tmp_path):
    optexp.train(
        algo="cem", population=4, out=str(tmp_path / "c"), iters=1, num_envs=2, progress=False
    )
    header = _header(tmp_path / "c" / "progress.csv")
    assert "population_best" in header and "search_std_mean" in header
    assert "kl" not in header and "vf_explained_variance" not in header


@dataclass(frozen=True, kw_only=True)
class ClipStats(PolicyStepStats):
    clip_fraction: float = stat(
        "fraction of clipped ratios", default=0.0, console=("clip", "{:>5.2f}")
    )


class ClipRule(TrustRegionRule):
    stats_type = ClipStats

    def step(self, problem):
        base = super().step(problem)
        return ClipStats(**dataclasses.asdict(base), clip_fraction=0.25)


@pytest.fixture
def clip_algo():
    @register("test-clip")
    class ClipTRPO(TRPO):
        @classmethod
        def make_rule(cls, cfg, policy):
            return ClipRule(max_kl=cfg.max_kl)

    try:
        yield "test-clip"
    finally:
        del REGISTRY["test-clip"]


def test_a_new_step_rule_s_statistics_become_columns(clip_algo, tmp_path, capsys):
    """One new record field (and the rule naming its record) is a new progress.csv column and
    console column; the logger, the trainer and the tests' lists are not edited."""
    res = optexp.train(
        algo=clip_algo, out=str(tmp_path / "r"), iters=2, **{**SMALL, "progress": True}
    )
    header = _header(tmp_path / "r" / "progress.csv")
    assert header.index("clip_fraction") == header.index("time_fvp_setup") + 1
    assert [r["clip_fraction"] for r in res.rows] == [0.25, 0.25]
    table = capsys.readouterr().out
    assert " clip " in table.splitlines()[0] + " " and "0.25" in table


def test_columns_must_be_documented_and_unique():
    @dataclass(frozen=True, kw_only=True)
    class Bare:
        x: float = 0.0

    with pytest.raises(TypeError, match=r"Bare.x is not a column"):
        columns_of(Bare)
    with pytest.raises(TypeError, match="not a statistics record"):
        columns_of(int)
    with pytest.raises(ValueError, match="'return_mean' is declared by both EpisodeStats and"):

        @dataclass(frozen=True, kw_only=True)
        class Clash:
            return_mean: float = stat("again")

        columns_of(EpisodeStats, Clash)
    with pytest.raises(ValueError, match="one-line description"):
        stat(" ")
    assert all(c.doc for c in columns_of(RunProgress, PolicyStepStats, StageTimes))


def test_the_logger_refuses_an_undeclared_statistic(tmp_path):
    log = RunLogger(run_dir=tmp_path, total_iters=1, show=False)
    try:
        with pytest.raises(ValueError, match=r"\['surprise'\] are no progress.csv column"):
            log.log({"iteration": 0, "env_steps": 1, "surprise": 1.0})
    finally:
        log.close()


def test_an_algorithm_without_stats_types_logs_episodes_and_times():
    names = [c.name for c in columns_for(object())]
    assert names[:4] == ["iteration", "env_steps", "wall_time", "return_mean"]
    assert names[-1] == "steps_per_second" and "kl" not in names


def test_an_older_progress_csv_resumes(tmp_path, capsys):
    """A file written before a column existed (here: without time_fvp_setup, and with a column
    this version does not write) is read and resumed: its rows and its columns are kept, and
    the column it lacks is named."""
    d = tmp_path / "r"
    optexp.train(out=str(d), iters=2, **SMALL)
    path = d / "progress.csv"
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    old_cols = [c for c in rows[0] if c != "time_fvp_setup"] + ["old_figure"]
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, old_cols, extrasaction="ignore", lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({**r, "old_figure": "7.5"})
    before = optexp.train(resume=d, iters=2, progress=False).rows
    capsys.readouterr()
    resumed = optexp.train(resume=d, iters=3, progress=False).rows
    assert "has no column time_fvp_setup (an earlier version wrote it)" in capsys.readouterr().err
    assert len(resumed) == 3
    assert resumed[:2] == before
    assert _header(path) == old_cols
    assert [r["old_figure"] for r in resumed[:2]] == [7.5, 7.5]
    assert math.isnan(resumed[2]["old_figure"]) and "time_fvp_setup" not in resumed[2]
    assert resumed[2]["kl"] > 0
