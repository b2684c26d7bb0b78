"""``optexp plot`` never pools different settings as if they were seeds (issue 23, item 1)."""

from __future__ import annotations

import math
import shutil
from pathlib import Path

import numpy as np
import pytest

import optexp
from optexp.cli import main
from optexp.run import plots
from optexp.run.logger import read_progress

SMALL = {"steps_per_iter": 200, "num_envs": 2, "progress": False}


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict[str, Path]:
    """Seeds 0, 1 of max_kl 0.01 and of max_kl 0.02 (2 iterations); seed 2 of 0.01, 3 iterations."""
    root = tmp_path_factory.mktemp("plotruns")
    out = {}
    for kl in (0.01, 0.02):
        for s in (0, 1):
            d = root / f"kl{kl}-s{s}"
            optexp.train(out=str(d), iters=2, seed=s, max_kl=kl, **SMALL)
            out[f"{kl}-{s}"] = d
    d = root / "kl0.01-s2-long"
    optexp.train(out=str(d), iters=3, seed=2, max_kl=0.01, **SMALL)
    out["0.01-2-long"] = d
    return out


def _returns(d: Path) -> np.ndarray:
    return np.array([r["return_mean"] for r in read_progress(d / "progress.csv")])


def _spy_plot(monkeypatch) -> dict[str, np.ndarray]:
    from matplotlib import pyplot as plt

    drawn: dict[str, np.ndarray] = {}
    real = plt.Axes.plot

    def spy(self, *args, label=None, **kw):
        drawn[label] = np.asarray(args[1])
        return real(self, *args, label=label, **kw)

    monkeypatch.setattr(plt.Axes, "plot", spy)
    return drawn


def test_different_settings_are_different_curves(runs, tmp_path, monkeypatch):
    drawn = _spy_plot(monkeypatch)
    dirs = [runs[k] for k in ("0.01-0", "0.02-0", "0.01-1", "0.02-1")]
    res = plots.plot_runs(dirs, tmp_path / "p.png")
    labels = [c.label for c in res.curves]
    assert labels == [
        "ContinuousCartPole-v0 trpo max_kl=0.01",
        "ContinuousCartPole-v0 trpo max_kl=0.02",
    ]
    assert [c.runs for c in res.curves] == [[dirs[0], dirs[2]], [dirs[1], dirs[3]]]
    assert [c.seeds for c in res.curves] == [[0, 1], [0, 1]]
    for kl, label in zip(("0.01", "0.02"), labels, strict=True):
        own = (_returns(runs[f"{kl}-0"]) + _returns(runs[f"{kl}-1"])) / 2
        (key,) = [k for k in drawn if k.startswith(label + " (")]
        assert key == f"{label} (mean ± s.e., 2 seeds)"
        np.testing.assert_allclose(drawn[key], own)  # pooled: the mean of all four


def test_same_seed_twice_is_refused(runs, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(runs["0.01-0"], copy)
    with pytest.raises(optexp.ConfigError, match="would hold seed 0 more than once"):
        plots.plot_runs([runs["0.01-0"], copy], tmp_path / "p.png")
    with pytest.raises(optexp.ConfigError, match="is given twice"):
        plots.plot_runs([runs["0.01-0"], runs["0.01-0"]], tmp_path / "p.png")
    assert not (tmp_path / "p.png").exists()


def test_common_range_cut_is_stated(runs, tmp_path, monkeypatch, capsys):
    drawn = _spy_plot(monkeypatch)
    dirs = [runs["0.01-0"], runs["0.01-1"], runs["0.01-2-long"]]
    main(["plot", *map(str, dirs), "--out", str(tmp_path / "p.png")])
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 2 and lines[1] == str(tmp_path / "p.png")
    assert lines[0] == (
        "curve 'ContinuousCartPole-v0 trpo': 3 runs (seeds 0, 1, 2): "
        + ", ".join(map(str, dirs))
        + "; env_steps 200..400 (cut from 600 to the range all its runs reached)"
    )
    (key,) = drawn
    assert key.endswith("(mean ± s.e., 3 seeds; cut at 400 env steps)")
    assert len(drawn[key]) == 2


def test_label_and_group_by_pool_on_purpose_with_a_warning(runs, tmp_path, capsys):
    dirs = [runs["0.01-0"], runs["0.02-1"]]
    main(["plot", *map(str, dirs), "--out", str(tmp_path / "p.png"), "--label", "a", "a"])
    out = capsys.readouterr()
    assert out.out.splitlines()[0].startswith("curve 'a': 2 runs (seeds 0, 1)")
    assert "its runs differ in max_kl" in out.out
    assert "warning: curve 'a' pools runs whose settings differ in max_kl" in out.err
    main(["plot", *map(str, dirs), "--out", str(tmp_path / "p.png"), "--group-by", "env", "algo"])
    assert "curve 'ContinuousCartPole-v0 trpo': 2 runs" in capsys.readouterr().out
    main(["plot", *map(str, dirs), "--out", str(tmp_path / "p.png"), "--group-by", "max_kl"])
    lines = capsys.readouterr().out.splitlines()
    assert [ln.split(":")[0] for ln in lines[:2]] == [
        "curve 'ContinuousCartPole-v0 trpo max_kl=0.01'",
        "curve 'ContinuousCartPole-v0 trpo max_kl=0.02'",
    ]


def test_single_run_curve_is_its_own_rows(runs, tmp_path, monkeypatch):
    drawn = _spy_plot(monkeypatch)
    res = plots.plot_runs([runs["0.02-0"]], tmp_path / "p.png")
    assert [c.label for c in res.curves] == ["ContinuousCartPole-v0 trpo"]
    np.testing.assert_array_equal(drawn["ContinuousCartPole-v0 trpo"], _returns(runs["0.02-0"]))
    assert not math.isnan(res.curves[0].x_range[0])
