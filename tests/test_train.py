"""End to end: the cart-pole learns; same seed, same numbers; resume continues bit for bit."""

import pytest
import torch

import optexp
from optexp.run.checkpoint import load_latest
from optexp.run.logger import is_timing

SMALL = {"steps_per_iter": 2000, "num_envs": 4, "progress": False}


def _strip(rows):
    return [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]


def test_cartpole_learns(tmp_path):
    """The embedded default reaches a mean return ≥ 950 (of 1000) within 40 iterations."""
    res = optexp.train(out=str(tmp_path / "run"), iters=40, target_return=950, progress=False)
    returns = [r["return_mean"] for r in res.rows]
    assert max(returns) >= 950, returns
    assert (tmp_path / "run" / "learning_curve.png").is_file()
    cols = set(res.rows[0])
    for c in (
        "iteration",
        "env_steps",
        "wall_time",
        "return_mean",
        "return_std",
        "episode_length_mean",
        "kl",
        "entropy",
        "surrogate_gain",
        "line_search_steps",
        "vf_explained_variance",
        "time_sampling",
        "time_policy",
        "time_value",
    ):
        assert c in cols
    # the steps are taken and use a good part of δ (not a property of the line search alone:
    # a wrong step length β or Fisher product shows up here)
    accepted = [r for r in res.rows if r["step_accepted"] == 1.0]
    assert len(accepted) >= 0.8 * len(res.rows)
    assert sorted(r["kl"] for r in accepted)[len(accepted) // 2] > 0.3 * 0.01


def test_same_seed_same_numbers(tmp_path):
    a = optexp.train(out=str(tmp_path / "a"), iters=3, seed=7, **SMALL)
    b = optexp.train(out=str(tmp_path / "b"), iters=3, seed=7, **SMALL)
    c = optexp.train(out=str(tmp_path / "c"), iters=3, seed=8, **SMALL)
    assert _strip(a.rows) == _strip(b.rows)
    assert _strip(a.rows) != _strip(c.rows)


@pytest.mark.parametrize(
    "extra", [{"vf_fit": "trust_region"}, {"vf_fit": "adam", "normalize_rewards": True}]
)
def test_resume_is_bit_for_bit(tmp_path, extra):
    full = optexp.train(out=str(tmp_path / "full"), iters=4, **extra, **SMALL)
    optexp.train(out=str(tmp_path / "part"), iters=2, **extra, **SMALL)
    resumed = optexp.train(resume=tmp_path / "part", iters=4, progress=False)
    assert _strip(resumed.rows) == _strip(full.rows)
    p1 = load_latest(tmp_path / "full").state["components"]["policy"]
    p2 = load_latest(tmp_path / "part").state["components"]["policy"]
    for k in p1:
        assert torch.equal(p1[k], p2[k])


def test_existing_run_folder_is_refused(tmp_path):
    optexp.train(out=str(tmp_path / "r"), iters=1, **SMALL)
    with pytest.raises(optexp.ConfigError, match="already holds a run"):
        optexp.train(out=str(tmp_path / "r"), iters=1, **SMALL)


def test_evaluate_reports_both_modes(tmp_path):
    from optexp.run.evaluate import evaluate

    optexp.train(out=str(tmp_path / "r"), iters=2, **SMALL)
    res = evaluate(tmp_path / "r", episodes=3)
    assert set(res) == {"stochastic", "deterministic"}
    for r in res.values():
        assert r["episodes"] == 3 and r["return_mean"] >= 1
    assert (tmp_path / "r" / "eval.json").is_file()


def test_console_table_and_tensorboard_events(tmp_path, capsys):
    optexp.train(out=str(tmp_path / "r"), iters=2, steps_per_iter=2000, num_envs=4, progress=True)
    out = capsys.readouterr().out
    assert "return" in out and "kl" in out  # the per-iteration table's header
    assert len([ln for ln in out.splitlines() if ln.strip().startswith(("0 ", "1 "))]) == 2
    try:
        import tensorboard  # noqa: F401
    except ImportError:
        return
    assert any((tmp_path / "r" / "events").iterdir())
