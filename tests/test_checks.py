"""The static checks CI runs (issue 18, item 8), as tests, so that README's one test command runs
them and a developer's ``python -m pytest`` fails where CI would.

- the import layers (``[tool.importlinter]`` in pyproject.toml): cli, experiments -> run ->
  config -> algos -> sampling -> envs, models -> core -> options, data -> errors; scg imports
  nothing of optexp but optexp.errors;
- ``ruff check`` and ``ruff format --check`` on src, tests, benchmarks and examples;
- mypy on src (``[tool.mypy]``).

The tools come with the ``test`` extra. Each runs on this checkout's ``src`` (``PYTHONPATH``),
whatever optexp an editable install points at.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINTED = ["src", "tests", "benchmarks", "examples"]


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT / "src"), *filter(None, [env.get("PYTHONPATH")])])
    env.setdefault("NO_COLOR", "1")
    try:
        return subprocess.run(
            [sys.executable, *args],
            cwd=ROOT,
            env=env,
            capture_output=True,
            text=True,
            timeout=600,
        )
    except FileNotFoundError as e:  # pragma: no cover - sys.executable always exists
        pytest.fail(f"cannot run {args[0]}: {e}")


def _check(name: str, *args: str) -> str:
    r = _run(*args)
    out = r.stdout + r.stderr
    if "No module named" in out and r.returncode != 0 and len(out) < 300:
        pytest.fail(f"{name} is not installed: pip install -e '.[test]' ({out.strip()})")
    assert r.returncode == 0, f"{name} failed (exit {r.returncode}):\n{out}"
    return out


def test_import_layers() -> None:
    out = _check(
        "lint-imports",
        "-c",
        "import sys; from importlinter.cli import lint_imports_command;"
        " sys.exit(lint_imports_command())",
        "--no-cache",
    )
    assert "0 broken" in out, out


def test_ruff_check() -> None:
    _check("ruff check", "-m", "ruff", "check", "--no-cache", *LINTED)


def test_ruff_format() -> None:
    _check("ruff format --check", "-m", "ruff", "format", "--check", "--no-cache", *LINTED)


def test_mypy() -> None:
    out = _check("mypy", "-m", "mypy")  # files and settings: [tool.mypy]; cache: .mypy_cache/
    assert "Success: no issues found" in out, out
