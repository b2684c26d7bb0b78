"""Kill test: SIGKILL a training process at random points, resume, and compare with a run that
was never interrupted, bit for bit (cart-pole and a MuJoCo task)."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import optexp
from optexp.run.checkpoint import load_latest
from optexp.run.logger import is_timing, read_progress

SRC = str(Path(__file__).parent.parent / "src")


def _strip(rows):
    return [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]


def _flags(cfg: dict) -> list[str]:
    out = []
    for k, v in cfg.items():
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):
            out.append(flag if v else "--no-" + k.replace("_", "-"))
        elif isinstance(v, tuple):
            out += [flag, *map(str, v)]
        else:
            out += [flag, str(v)]
    return out


def _equal_states(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_equal_states(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_equal_states(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, torch.Tensor):
        return torch.equal(a, b)
    if hasattr(a, "shape"):  # numpy
        return a.shape == b.shape and a.dtype == b.dtype and (a == b).all()
    return a == b


CASES = {
    "cartpole": {"steps_per_iter": 200, "num_envs": 2},
    "hopper": {
        "env": "Hopper-v5",
        "steps_per_iter": 256,
        "num_envs": 2,
        "policy_hidden": (16,),
        "vf_hidden": (16,),
    },
}


@pytest.mark.parametrize("case", list(CASES))
def test_random_sigkills_then_resume_is_bit_for_bit(case, tmp_path):
    if case == "hopper":
        pytest.importorskip("mujoco")
    cfg, iters, kills = CASES[case], 6, 3
    rng = random.Random(f"kill-{case}")
    d = tmp_path / "killed"
    env = {**os.environ, "PYTHONPATH": SRC}
    base = [sys.executable, "-m", "optexp.cli", "train", "--no-progress"]
    for _ in range(kills):
        if (d / "config.json").is_file():
            cmd = [*base, "--resume", str(d)]
        else:
            cmd = [*base, "--out", str(d), "--iters", str(iters), *_flags(cfg)]
        before = len(read_progress(d / "progress.csv"))
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        wait_rows = rng.randint(0, 1)  # a random point: after 0-1 new rows and a random delay
        deadline = time.time() + 60
        while proc.poll() is None and time.time() < deadline:
            if len(read_progress(d / "progress.csv")) >= before + wait_rows:
                break
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.3))
        proc.kill()
        proc.wait()
    resumed = optexp.train(resume=d, progress=False)
    unbroken = optexp.train(out=str(tmp_path / "unbroken"), iters=iters, progress=False, **cfg)
    assert len(resumed.rows) == iters
    assert _strip(resumed.rows) == _strip(unbroken.rows)
    a = load_latest(d).state
    b = load_latest(tmp_path / "unbroken").state
    assert _equal_states(a["components"], b["components"])
