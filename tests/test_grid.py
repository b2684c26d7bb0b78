"""The grid runner's bookkeeping: a finished cell made under other settings is an error, failed
cells are skipped unless retried."""

import math
import time
import warnings

import numpy as np
import pytest

from optexp.experiments.grid import (
    DONE,
    FAILED,
    Cell,
    StaleCellError,
    curves,
    run_grid,
    stale_keys,
)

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


def test_curves_average_the_seeds_with_episodes_and_join_the_gaps():
    """Iterations without a finished episode (NaN) are left out per seed, not per column."""
    nan = math.nan
    ys = [[1.0, nan, 3.0, nan], [5.0, nan, nan, nan], [6.0, nan, 7.0, nan]]
    runs = [{"rows": [{"iteration": i, "return_mean": y} for i, y in enumerate(r)]} for r in ys]
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no "mean of empty slice"
        xs, m, se = curves(runs)
    np.testing.assert_array_equal(xs, [0.0, 2.0])  # iterations 1 and 3: no seed has a value
    np.testing.assert_allclose(m, [4.0, 5.0])
    # se over the k seeds with a value: iteration 0 (1, 5, 6), iteration 2 (3, 7)
    np.testing.assert_allclose(
        se, [np.std([1, 5, 6], ddof=1) / 3**0.5, np.std([3, 7], ddof=1) / 2**0.5]
    )
    one = [{"rows": [{"iteration": 0, "return_mean": 2.0}, {"iteration": 1, "return_mean": nan}]}]
    xs, m, se = curves(one)
    np.testing.assert_array_equal(xs, [0.0])
    np.testing.assert_array_equal(se, [0.0])


def test_curves_interpolate_runs_with_different_step_grids():
    """CEM's iterations take different numbers of steps: curves against env_steps interpolate
    every run onto the range all of them cover."""
    from optexp.experiments.grid import curves

    a = {"rows": [{"env_steps": x, "return_mean": y} for x, y in [(0, 0.0), (100, 10.0)]]}
    b = {"rows": [{"env_steps": x, "return_mean": y} for x, y in [(20, 4.0), (60, 8.0), (90, 2.0)]]}
    xs, m, se = curves([a, b], "env_steps")
    assert xs[0] == 20 and xs[-1] == 90 and len(xs) == 100
    i = int(np.argmin(abs(xs - 60)))
    ya = xs[i] / 10
    yb = 8.0 - (xs[i] - 60) * 0.2 if xs[i] >= 60 else 4.0 + (xs[i] - 20) * 0.1
    assert m[i] == pytest.approx((ya + yb) / 2)
    assert se[i] == pytest.approx(abs(ya - yb) / 2)  # two values: std/√2 = |a − b|/2
