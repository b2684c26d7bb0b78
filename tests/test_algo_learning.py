"""Each algorithm improves the default cart-pole in a CI-sized run, and resumes bit for bit."""

import math

import pytest

import optexp
from optexp.run.logger import is_timing

CASES = {
    "trpo": {"algo": "trpo"},
    "trpo-vine": {"algo": "trpo", "sampling": "vine", "vine_trunk_len": 500},
    "trpo-empirical": {"algo": "trpo", "fisher": "empirical"},
    "trpo-hessian": {"algo": "trpo", "fisher": "hessian"},
    "trpo-max-kl": {"algo": "trpo", "kl": "max", "max_kl": 0.05},
    "npg": {"algo": "npg"},
    "vpg": {"algo": "vpg"},
    "cem": {"algo": "cem"},
    "cma": {"algo": "cma"},
}


@pytest.mark.parametrize("name", list(CASES))
def test_algorithm_improves_cartpole(tmp_path, name):
    """The last iteration's mean return exceeds the first's by more than 5 standard errors
    (each from that iteration's episodes: return_std / sqrt(episodes))."""
    res = optexp.train(out=str(tmp_path / name), iters=6, progress=False, seed=0, **CASES[name])
    first, last = res.rows[0], res.rows[-1]
    se = lambda r: r["return_std"] / math.sqrt(r["episodes"])
    gain = last["return_mean"] - first["return_mean"]
    assert gain > 5 * math.hypot(se(first), se(last)), [r["return_mean"] for r in res.rows]


@pytest.mark.parametrize("name", ["trpo-vine", "cem", "cma", "vpg"])
def test_resume_is_bit_for_bit(tmp_path, name):
    kw = {**CASES[name], "progress": False, "num_envs": 4}
    if name == "vpg":
        kw["steps_per_iter"] = 4000  # single path's batch (vine, cem and cma do not read it)
    if name == "trpo-vine":
        kw.update(vine_trunk_len=200, vine_q_values=80)
    if name in ("cem", "cma"):
        kw.update(population=8)
    full = optexp.train(out=str(tmp_path / "full"), iters=3, **kw)
    optexp.train(out=str(tmp_path / "part"), iters=1, **kw)
    resumed = optexp.train(resume=tmp_path / "part", iters=3, progress=False)
    strip = lambda rows: [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]
    assert strip(resumed.rows) == strip(full.rows)
