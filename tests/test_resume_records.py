"""Resume that records what it does (issue 23, items 2 and 3): progress.csv is appended to and
never rewritten, a missing or short progress.csv is refused, and every resume either applies a
change (config.json and changes.log) or refuses it."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import pytest

import optexp
from optexp.errors import CheckpointError

SMALL = {"steps_per_iter": 200, "num_envs": 2, "progress": False}


@pytest.fixture(scope="module")
def run2(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("r2") / "run"
    optexp.train(out=str(d), iters=2, **SMALL)
    return d


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _rows(d: Path) -> list[dict[str, str]]:
    with (d / "progress.csv").open(newline="") as f:
        return list(csv.DictReader(f))


# --- item 2: progress.csv ------------------------------------------------------------------


def test_resume_keeps_progress_csv_byte_for_byte(run2, tmp_path):
    d = _copy(run2, tmp_path / "run")
    before = (d / "progress.csv").read_bytes()
    optexp.train(resume=d, iters=3, progress=False)
    mid = (d / "progress.csv").read_bytes()
    assert mid.startswith(before) and len(mid) > len(before)
    optexp.train(resume=d, iters=4, progress=False)
    after = (d / "progress.csv").read_bytes()
    assert after.startswith(mid)
    assert [int(r["iteration"]) for r in _rows(d)] == [0, 1, 2, 3]  # ints, never 0.0
    assert [int(r["env_steps"]) for r in _rows(d)] == [200, 400, 600, 800]


def test_rows_past_the_checkpoint_are_dropped_and_the_rest_kept(tmp_path):
    """checkpoint_every 2: iteration 2's row has no checkpoint of its own; a resume from
    iter-000002.pt drops that row (and a half-written one) and keeps rows 0-1 as written."""
    d = tmp_path / "run"
    optexp.train(out=str(d), iters=3, checkpoint_every=2, **SMALL)
    (d / "checkpoints" / "iter-000003.pt").unlink()
    text = (d / "progress.csv").read_bytes()
    lines = text.splitlines(keepends=True)
    assert len(lines) == 4
    with (d / "progress.csv").open("ab") as f:
        f.write(b"3,80")  # a row cut short by a kill
    optexp.train(resume=d, progress=False)
    assert (d / "progress.csv").read_bytes().startswith(b"".join(lines[:3]))
    assert [int(r["iteration"]) for r in _rows(d)] == [0, 1, 2]


@pytest.mark.parametrize("damage", ["missing", "short", "header-only"])
def test_missing_or_short_progress_csv_is_refused(damage, run2, tmp_path):
    d = _copy(run2, tmp_path / "run")
    p = d / "progress.csv"
    lines = p.read_bytes().splitlines(keepends=True)
    if damage == "missing":
        p.unlink()
    elif damage == "short":
        p.write_bytes(b"".join(lines[:-1]))
    else:
        p.write_bytes(lines[0])
    before = {q.name: q.read_bytes() for q in d.iterdir() if q.is_file()}
    with pytest.raises(CheckpointError, match=r"progress\.csv") as e:
        optexp.train(resume=d, iters=4, progress=False)
    assert "\n" not in str(e.value)
    assert {q.name: q.read_bytes() for q in d.iterdir() if q.is_file()} == before


# --- item 3: every resume applies and records a change, or refuses it ----------------------


def _state(d: Path) -> dict[str, bytes]:
    return {q.name: q.read_bytes() for q in sorted(d.rglob("*")) if q.is_file()}


@pytest.mark.parametrize(
    "change",
    [{"target_return": 60.0}, {"keep_checkpoints": 1}, {"iters": 1}, {"total_steps": 200}],
    ids=lambda c: next(iter(c)),
)
def test_a_change_that_would_not_run_is_refused_and_nothing_written(change, run2, tmp_path):
    d = _copy(run2, tmp_path / "run")
    before = _state(d)
    with pytest.raises(optexp.ConfigError, match=r"is already finished .* so nothing was changed"):
        optexp.train(resume=d, progress=False, **change)
    after = _state(d)
    after.pop("run.lock", None), before.pop("run.lock", None)
    assert after == before  # no changes.log line, config.json as it was


def test_progress_flag_on_a_finished_run_is_no_error(run2, tmp_path, capsys):
    """--progress only says how this command shows the run: a finished run shows nothing,
    so scripts that always pass it get the "already finished" answer, and nothing is written."""
    d = _copy(run2, tmp_path / "run")
    before = _state(d)
    assert optexp.train(resume=d, progress=True).status == "already_finished"
    assert "is already finished" in capsys.readouterr().out
    after = _state(d)
    after.pop("run.lock", None), before.pop("run.lock", None)
    assert after == before


def test_iters_after_total_steps_records_the_cleared_budget(tmp_path, capsys):
    d = tmp_path / "run"
    optexp.train(out=str(d), total_steps=400, **SMALL)
    optexp.train(resume=d, total_steps=600, progress=False)
    log = (d / "changes.log").read_text().splitlines()
    assert log[-1].endswith("resume: iters 2 -> 3; total_steps 400 -> 600")
    optexp.train(resume=d, iters=4, progress=False)
    cfg = json.loads((d / "config.json").read_text())
    assert (cfg["iters"], cfg["total_steps"]) == (4, None)
    log = (d / "changes.log").read_text().splitlines()
    assert log[-1].endswith("resume: iters 3 -> 4; total_steps 600 -> None")
    out = capsys.readouterr().out
    assert "iters 3 -> 4; total_steps 600 -> None (logged in changes.log)" in out


def test_target_return_none_clears_a_reached_target(tmp_path, capsys):
    from optexp.cli import main

    d = tmp_path / "run"
    res = optexp.train(out=str(d), iters=3, target_return=-1e9, **SMALL)
    assert res.status == "target_reached" and len(res.rows) == 1
    capsys.readouterr()
    assert optexp.train(resume=d, progress=False).status == "already_finished"
    assert "resume with --target-return none (or a higher target)" in capsys.readouterr().out
    with pytest.raises(optexp.ConfigError, match="iters 3 -> 5 would not continue it"):
        optexp.train(resume=d, iters=5, progress=False)
    main(["train", "--resume", str(d), "--target-return", "none"])
    cfg = json.loads((d / "config.json").read_text())
    assert cfg["target_return"] is None
    assert [int(r["iteration"]) for r in _rows(d)] == [0, 1, 2]
    assert (d / "changes.log").read_text().endswith("target_return -1000000000.0 -> None\n")


def test_a_checkpoint_copied_by_hand_is_never_used_and_set_aside(run2, tmp_path, capsys):
    d = _copy(run2, tmp_path / "run")
    ck = d / "checkpoints"
    shutil.copy(ck / "iter-000001.pt", ck / "iter-000009.pt")
    shutil.copy(ck / "iter-000001.pt.sha256", ck / "iter-000009.pt.sha256")
    agent = optexp.load(d)
    err = capsys.readouterr().err
    assert "holds the state after 1 iterations, not 9 (renamed or copied by hand)" in err
    assert agent.iterations == 2  # the newest real one, as resume uses
    optexp.train(resume=d, iters=3, progress=False)
    assert "set aside iter-000009.pt" in capsys.readouterr().err
    names = sorted(p.name for p in ck.iterdir())
    assert "iter-000009.pt" not in names and "iter-000009.pt.skipped" in names
    assert optexp.load(d).iterations == 3
