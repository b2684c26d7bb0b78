"""The grid runner's bookkeeping: a finished cell made under other settings is an error, failed
cells are skipped unless retried."""

import time

import pytest

from optexp.experiments.grid import DONE, FAILED, Cell, StaleCellError, run_grid, stale_keys

TINY = {"env": "cartpole", "iters": 1, "steps_per_iter": 200, "num_envs": 1, "torch_threads": 1}


def test_a_finished_cell_with_other_settings_is_an_error(tmp_path):
    cell = Cell("cartpole", "trpo", 0, dict(TINY))
    run_grid([cell], tmp_path)
    assert (cell.folder(tmp_path) / DONE).is_file()
    assert stale_keys(cell, tmp_path) == []
    run_grid([cell], tmp_path)  # the same cell again: skipped, no error
    changed = Cell("cartpole", "trpo", 0, {**TINY, "lam": 0.5, "policy_hidden": (8,)})
    assert stale_keys(changed, tmp_path) == ["lam", "policy_hidden"]
    with pytest.raises(StaleCellError, match=r"lam 0\.97 → 0\.5.*another --out"):
        run_grid([changed], tmp_path)
    more = Cell("cartpole", "trpo", 0, {**TINY, "iters": 2})  # finished at 1: not the same run
    assert stale_keys(more, tmp_path) == ["iters"]
    env = Cell("cartpole", "trpo", 0, {**TINY, "env_kwargs": {"x_threshold": 3.0}})
    assert stale_keys(env, tmp_path) == ["env_kwargs"]  # a changed reward or model counts too
    # an unfinished run may grow its iteration count (it resumes to the new one)
    (cell.folder(tmp_path) / DONE).unlink()
    assert stale_keys(more, tmp_path) == []


def test_failed_cells_are_skipped_unless_retried(tmp_path):
    bad = Cell("cartpole", "trpo", 0, {**TINY, "lam": 2.0})  # the config check rejects it
    (res,) = run_grid([bad], tmp_path)
    assert "lam" in res["error"]
    failed = bad.folder(tmp_path) / FAILED
    t0 = failed.stat().st_mtime_ns
    time.sleep(0.01)
    assert run_grid([bad], tmp_path) == []  # skipped
    assert failed.stat().st_mtime_ns == t0
    (res,) = run_grid([bad], tmp_path, retry_failed=True)
    assert "lam" in res["error"] and failed.stat().st_mtime_ns != t0
