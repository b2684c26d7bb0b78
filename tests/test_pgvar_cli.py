"""``optexp pgvar``: the bias/variance meter on a run's policy, from the command line."""

import json

import numpy as np
import pytest
import torch

import optexp
from optexp.cli import main
from optexp.core.normalization import RunningNormalizer
from optexp.experiments.cli import _OnRawObs
from optexp.models.policies import GaussianPolicy

TINY = ["--batches", "2", "--reference-batches", "2", "--trajectories", "2", "--gammas", "0.99",
        "--lams", "0,1"]  # fmt: skip


def test_pgvar_on_a_fresh_cartpole_writes_plot_and_numbers(tmp_path, capsys):
    out = tmp_path / "pg.png"
    main(["pgvar", "--train-iters", "1", *TINY, "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(out.with_suffix(".json").read_text())
    assert np.shape(data["bias"]) == np.shape(data["variance"]) == (1, 2)
    assert data["trajectories_per_batch"] == 2 and data["lams"] == [0.0, 1.0]
    assert "0.99   1" in capsys.readouterr().out


def test_pgvar_reads_a_run_folder_and_refuses_one_without_v(tmp_path, capsys):
    run = tmp_path / "r"
    optexp.train(out=str(run), iters=1, steps_per_iter=200, num_envs=2, progress=False)
    main(["pgvar", "--run", str(run), *TINY, "--out", str(tmp_path / "a.png")])
    assert (tmp_path / "a.png").is_file()
    novf = tmp_path / "n"
    optexp.train(
        out=str(novf), iters=1, steps_per_iter=200, num_envs=2, baseline="time", progress=False
    )
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        main(["pgvar", "--run", str(novf), *TINY, "--out", str(tmp_path / "b.png")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert "has no value function" in err and len(err.splitlines()) == 1


def test_pgvar_out_must_be_png(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["pgvar", *TINY, "--out", str(tmp_path / "x.txt")])
    assert e.value.code == 2 and "must end in .png" in capsys.readouterr().err


def test_networks_see_normalized_observations():
    """The meter feeds raw observations; the run's networks were trained on normalized ones."""
    norm = RunningNormalizer(3)
    norm.update(np.array([[1.0, 2.0, 3.0], [3.0, -2.0, 5.0]]))
    pol = GaussianPolicy(obs_dim=3, act_dim=1, hidden=())
    wrapped = _OnRawObs(net=pol, normalizer=norm)
    x = torch.tensor([[2.0, 0.5, 4.5]])
    z = torch.tensor([[0.0, 0.25, 0.5]])  # (x − mean) / std by hand: mean (2, 0, 4), std (1, 2, 1)
    torch.testing.assert_close(wrapped(x).mean, pol(z).mean, atol=1e-5, rtol=1e-5)
    assert [p.data_ptr() for p in wrapped.parameters()] == [p.data_ptr() for p in pol.parameters()]
