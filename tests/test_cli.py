"""The command line: flags, config files, one-line errors with exit status 2."""

import json
import subprocess
import sys

import pytest

from optexp.cli import main
from optexp.config import TrainConfig, make_config


def _run(*args):
    return subprocess.run(
        [sys.executable, "-m", "optexp.cli", *args], capture_output=True, text=True, timeout=120
    )


def test_bad_config_file_keys(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"max_kll": 0.02}))
    r = _run("train", "--config", str(f))
    assert r.returncode == 2 and "unknown config key 'max_kll'" in r.stderr
    assert "did you mean 'max_kl'" in r.stderr
    f.write_text(json.dumps({"cg_iters": "many"}))
    r = _run("train", "--config", str(f))
    assert r.returncode == 2 and "cg_iters must be an integer" in r.stderr


def test_precedence_defaults_preset_file_flags(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text('env = "Hopper-v5"\nmax_kl = 0.02\ncg_iters = 7\n')
    cfg = make_config({"cg_iters": 12}, f)
    assert cfg.policy_hidden == (64, 64)  # Hopper preset
    assert cfg.max_kl == 0.02  # file
    assert cfg.cg_iters == 12  # flag beats file
    assert make_config().env == TrainConfig().env
    assert make_config({"env": "Acrobot-v1"}).policy_hidden == (64, 64)  # generic preset


def test_train_evaluate_plot_through_cli(tmp_path, capsys):
    run = tmp_path / "run"
    main(
        [
            "train",
            "--out",
            str(run),
            "--iters",
            "2",
            "--steps-per-iter",
            "1000",
            "--num-envs",
            "2",
            "--no-progress",
            "--policy-hidden",
            "8",
            "--vf-hidden",
            "8",
        ]
    )
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["policy_hidden"] == [8] and cfg["iters"] == 2
    main(["evaluate", str(run), "--episodes", "2", "--deterministic"])
    out = capsys.readouterr().out
    assert "deterministic" in out and "stochastic" not in out
    png = tmp_path / "curves.png"
    main(["plot", str(run), "--out", str(png)])
    assert png.stat().st_size > 1000
    with pytest.raises(SystemExit) as e:
        main(["plot", str(tmp_path / "nothing")])
    assert e.value.code == 2
