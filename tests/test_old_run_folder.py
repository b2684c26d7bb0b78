"""A run folder written by the version before the composition refactor (issue #18) still loads,
evaluates and resumes: ``tests/fixtures/run_v0`` (2 iterations of the default cart-pole,
seed 3, 200-step batches; its config.json has no ``vec_env`` or torso keys)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

import optexp
from optexp.run.logger import read_progress

FIXTURE = Path(__file__).parent / "fixtures" / "run_v0"


def test_an_old_run_folder_evaluates_and_resumes(tmp_path):
    run = tmp_path / "run_v0"
    shutil.copytree(FIXTURE, run)
    agent = optexp.load(run)
    a = agent.predict(np.zeros((1, 4), dtype=np.float32))
    assert np.all(np.isfinite(a))
    before = read_progress(run / "progress.csv")
    assert [int(r["iteration"]) for r in before] == [0, 1]
    res = optexp.train(resume=run, iters=3, progress=False)
    rows = read_progress(run / "progress.csv")
    assert [int(r["iteration"]) for r in rows] == [0, 1, 2]
    assert rows[:2] == before  # the old rows are kept
    assert res.rows[-1]["env_steps"] == 600
