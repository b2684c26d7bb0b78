"""``optexp.scg`` stands alone: importing it loads neither gymnasium nor the trainer (issue 18)."""

from __future__ import annotations

import os
import subprocess
import sys

import optexp.scg.record as record
from optexp import scg

SRC = os.path.join(os.path.dirname(__file__), "..", "..", "src")


def test_import_scg_loads_no_trainer_and_no_gymnasium():
    code = (
        "import sys, optexp.scg\n"
        "bad = [m for m in sys.modules if m == 'gymnasium' or m.startswith('gymnasium.')"
        " or m.startswith(('optexp.run', 'optexp.config', 'optexp.agent', 'optexp.algos',"
        " 'optexp.envs', 'optexp.sampling'))]\n"
        "scg = sorted(m for m in sys.modules if m.startswith('optexp') and m != 'optexp'"
        " and not m.startswith('optexp.scg'))\n"
        "print(bad, scg)\n"
    )
    env = {**os.environ, "PYTHONPATH": os.path.abspath(SRC)}
    out = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True
    ).stdout.strip()
    # nothing of optexp outside scg but the shared error module
    assert out == "[] ['optexp.errors']", out


def test_record_module_and_sample_function_do_not_clash():
    assert record.Sample is scg.Sample
    assert callable(scg.sample) and scg.sample.__module__ == "optexp.scg.trace"


def test_lazy_top_level_names_still_import():
    from optexp import Agent, ConfigError, RunResult, TrainConfig, load, make_config, train

    assert all(callable(x) for x in (Agent, load, TrainConfig, make_config, train, RunResult))
    assert issubclass(ConfigError, Exception)


def test_scg_errors_are_optexp_errors():
    from optexp.errors import OptexpError, SCGError

    assert scg.SCGError is SCGError and issubclass(scg.TraceError, OptexpError)
    assert issubclass(scg.SCGError, ValueError)
