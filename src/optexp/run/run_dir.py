"""Run folders: default names, checks before anything is written, a lock, and clean-up.

A run folder holds ``config.json``, ``progress.csv``, ``checkpoints/``, ``events/`` and
``run.lock``. The lock is an ``fcntl.flock`` on ``run.lock`` held for the whole run: the kernel
drops it when the process dies (even by SIGKILL), so a stale lock is taken over without asking,
while a live run's folder is refused.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import json
import os
import re
import shutil
from pathlib import Path
from typing import Any

from optexp.errors import ConfigError
from optexp.run.checkpoint import atomic_write_bytes

LOCK = "run.lock"
CONFIG = "config.json"
RUN_FILES = (CONFIG, "progress.csv", "checkpoints", "events", LOCK, "changes.log")


def folder_name(env: str, algo: str, seed: int) -> str:
    """``<env>-<algo>-s<seed>`` with the environment's id (``pkg.mod:Id-v0`` gives ``Id-v0``)."""
    from optexp.envs.make import canonical_env_id

    env_id = canonical_env_id(env).split(":")[-1].split("/")[-1]
    env_id = re.sub(r"[^\w.\-]+", "_", env_id) or "env"
    return f"{env_id}-{algo}-s{seed}"


def default_run_dir(env: str, algo: str, seed: int, root: Path = Path("runs")) -> Path:
    """``runs/<env>-<algo>-s<seed>``, or the first free ``...-2``, ``...-3``."""
    base = root / folder_name(env, algo, seed)
    path, k = base, 1
    while path.exists():
        k += 1
        path = base.with_name(f"{base.name}-{k}")
    return path


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def check_new_run_dir(path: Path) -> None:
    """Refuse a ``--out`` that is a file, holds a run or other files, or cannot be written."""
    if path.exists() and not path.is_dir():
        raise ConfigError(f"--out {str(path)!r} is an existing file: give a folder path")
    if path.is_dir():
        if (path / CONFIG).exists():
            raise ConfigError(
                f"run folder {str(path)!r} already holds a run: resume it with "
                f"--resume {path} or choose another --out"
            )
        if any(p.name != LOCK for p in path.iterdir()):
            raise ConfigError(
                f"--out {str(path)!r} exists and is not empty: choose a new or empty folder"
            )
    parent = _nearest_existing(path)
    if not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"--out {str(path)!r} is not writable (no write permission on {parent})")


def check_run_dir(path: Path, action: str) -> None:
    """Refuse a folder that does not exist or is not an optexp run (for ``action``)."""
    if not path.exists():
        raise ConfigError(f"cannot {action} {str(path)!r}: no such folder")
    if not path.is_dir():
        raise ConfigError(f"cannot {action} {str(path)!r}: not a folder")
    if not (path / CONFIG).is_file():
        raise ConfigError(
            f"cannot {action} {str(path)!r}: not an optexp run folder (no config.json)"
        )


def read_config_json(path: Path) -> dict[str, Any]:
    """The run's config.json as a dict, or one-line :class:`ConfigError`."""
    f = path / CONFIG
    try:
        data = json.loads(f.read_bytes().decode("utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        reason = getattr(e, "strerror", None) or str(e).splitlines()[0]
        raise ConfigError(f"{str(f)!r} is not valid JSON: {reason}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{str(f)!r} must hold a JSON object of config keys")
    return data


def portable_out(out: str) -> str:
    """``out`` as ``config.json`` stores it: relative to the current directory when the folder
    lies under it, else the folder's name only, so that a committed run folder names no
    machine's paths (``out`` is never read back: a resume uses the folder it is given)."""
    if not out:
        return out
    p = Path(out)
    if not p.is_absolute():
        return p.as_posix()
    try:
        return p.resolve().relative_to(Path.cwd().resolve()).as_posix()
    except ValueError:
        return p.name


def write_config_json(path: Path, cfg: dict[str, Any]) -> None:
    if "out" in cfg:
        cfg = {**cfg, "out": portable_out(str(cfg["out"]))}
    atomic_write_bytes(path / CONFIG, (json.dumps(cfg, indent=2) + "\n").encode())


class RunLock:
    """An exclusive, process-lifetime lock on a run folder (``fcntl.flock`` on ``run.lock``)."""

    def __init__(self, *, run_dir: Path) -> None:
        self.path = Path(run_dir) / LOCK
        self.fd: int | None = None

    def acquire(self) -> RunLock:
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            holder = ""
            with contextlib.suppress(OSError, IndexError):
                holder = os.pread(fd, 64, 0).decode(errors="replace").split()[0]
            os.close(fd)
            if e.errno in (errno.EAGAIN, errno.EACCES):
                who = f" (pid {holder})" if holder else ""
                raise ConfigError(
                    f"run folder {str(self.path.parent)!r} is in use by a live run{who}: wait "
                    "for it to finish or stop it first"
                ) from None
            raise
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {os.uname().nodename}\n".encode(), 0)
        self.fd = fd
        return self

    def release(self) -> None:
        if self.fd is not None:
            os.close(self.fd)  # closing drops the flock
            self.fd = None


def missing_parents(path: Path) -> list[Path]:
    """The folders above ``path`` that do not exist yet (deepest first): a start that fails
    removes those it made (:func:`remove_empty`), so ``--out x/y/z/run`` leaves no ``x/y/z``."""
    out, p = [], Path(path).absolute().parent
    while not p.exists() and p != p.parent:
        out.append(p)
        p = p.parent
    return out


def remove_empty(folders: list[Path]) -> None:
    """Remove each folder of ``folders`` (deepest first) that is empty; keep the others."""
    for p in folders:
        with contextlib.suppress(OSError):
            p.rmdir()


def remove_new_run(path: Path, created: bool) -> None:
    """Undo a start that failed before its first checkpoint: the folder (if this run made it)
    or the files a run writes (if it was an existing empty folder)."""
    if created:
        shutil.rmtree(path, ignore_errors=True)
        return
    for name in RUN_FILES:
        p = path / name
        if p.is_dir():
            shutil.rmtree(p, ignore_errors=True)
        else:
            p.unlink(missing_ok=True)
