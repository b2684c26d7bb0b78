"""Equal environment-step budgets (Figure 4): max_env_steps stops a run, CEM's [SL06] noise
schedule on environment steps."""

import pytest

import optexp
from optexp.algos.cem import CrossEntropyMethod
from optexp.config import make_config
from optexp.run.trainer import build


def test_max_env_steps_stops_a_population_run_at_the_budget(tmp_path):
    kw = {"env": "cartpole", "algo": "cem", "population": 4, "num_envs": 2, "progress": False}
    res = optexp.train(out=str(tmp_path / "r"), iters=1000, max_env_steps=300, **kw)
    steps = [r["env_steps"] for r in res.rows]
    assert res.status == "budget_reached"
    assert steps[-1] >= 300 and (len(steps) == 1 or steps[-2] < 300)  # the crossing iteration
    assert len(steps) < 1000
    again = optexp.train(resume=str(tmp_path / "r"), progress=False)
    assert again.status == "already_finished" and len(again.rows) == len(steps)


def test_max_env_steps_is_inert_for_a_batch_that_fits():
    cfg = make_config({"env": "cartpole", "iters": 3, "steps_per_iter": 400, "num_envs": 2,
                       "max_env_steps": 1200})  # fmt: skip
    assert cfg.max_env_steps == 1200 and cfg.iters == 3


def test_cem_extra_noise_on_environment_steps():
    base = {"env": "cartpole", "num_envs": 2, "progress": False, "algo": "cem"}
    c = build(make_config({**base, "cem_extra_var": 0.5, "cem_extra_decay_steps": 1000}))
    cem = c.algo
    assert isinstance(cem, CrossEntropyMethod)
    cem.iter, cem.env_steps = 40, 250  # the iteration count is not read
    assert cem.extra_noise() == pytest.approx(0.5 * 0.75, rel=1e-15)
    cem.env_steps = 1500
    assert cem.extra_noise() == 0.0
    c.algo.iteration()
    assert cem.env_steps > 1500  # counts the steps of each iteration
    st = cem.state_dict()
    cem.env_steps = 0
    cem.load_state_dict(st)
    assert cem.env_steps > 1500
    c.env.close()


def test_config_json_names_no_machine_path(tmp_path, monkeypatch):
    """Item 7 of issue 21: a committed run folder must not store the absolute path of the
    machine that ran it; resuming from another place still works."""
    import json
    import shutil

    from optexp.run.run_dir import portable_out

    monkeypatch.chdir(tmp_path)
    kw = {"iters": 1, "steps_per_iter": 200, "num_envs": 2, "progress": False}
    optexp.train(out=str(tmp_path / "a" / "run"), **kw)
    assert json.loads((tmp_path / "a" / "run" / "config.json").read_text())["out"] == "a/run"
    optexp.train(out="b/run", **kw)
    assert json.loads((tmp_path / "b" / "run" / "config.json").read_text())["out"] == "b/run"
    assert portable_out("/elsewhere/x/run") == "run" and portable_out("") == ""
    moved = tmp_path / "moved"
    shutil.move(str(tmp_path / "a" / "run"), moved)
    res = optexp.train(resume=str(moved), iters=2, progress=False)
    assert len(res.rows) == 2
    assert str(tmp_path) not in (moved / "config.json").read_text()
