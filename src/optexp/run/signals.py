"""Stop signals: SIGTERM and SIGHUP stop a run like Ctrl-C, and no signal splits a checkpoint.

Slurm, Kubernetes and Ray stop a job with SIGTERM, a closed terminal sends SIGHUP, and a closed
pipe (``optexp train | head``) gives ``BrokenPipeError`` on the next write. While
:func:`stop_on_signals` is active each of them raises :class:`Stopped` (a
``KeyboardInterrupt``) in the main thread, so the trainer's Ctrl-C path runs: the message with
the resume command, the clean-up of a run stopped before its first checkpoint, and the exit
status ``128 + signal`` (130 for SIGINT, 129 for SIGHUP, 141 for a broken pipe, 143 for
SIGTERM). Inside :func:`deferred` (a checkpoint and its checksum being written) a signal is held
and raised when the block ends.
"""

from __future__ import annotations

import contextlib
import functools
import signal
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
_pending: list[int] = []
_depth = [0]  # > 0 inside deferred()
_active = [0]  # > 0 inside stop_on_signals()

F = TypeVar("F", bound=Callable[..., Any])


class Stopped(KeyboardInterrupt):
    """A stop signal (or a closed output pipe) during a run; ``signum`` names it."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal_name(signum))
        self.signum = signum


def signal_name(signum: int) -> str:
    return "a broken pipe" if signum == signal.SIGPIPE else signal.Signals(signum).name


def signum_of(e: BaseException) -> int:
    """The signal behind a stop: its own, SIGPIPE for a broken pipe, SIGINT for Ctrl-C."""
    if isinstance(e, BrokenPipeError):
        return signal.SIGPIPE
    return int(getattr(e, "signum", signal.SIGINT))


def exit_status(e: BaseException) -> int:
    """``128 + signal`` for a stop (130 for a plain KeyboardInterrupt, 141 for a broken pipe)."""
    return 128 + signum_of(e)


def _handler(signum: int, _frame: Any) -> None:
    if _depth[0] > 0:
        _pending.append(signum)
        return
    raise Stopped(signum)


@contextlib.contextmanager
def _installed() -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread() or _active[0] > 0:
        yield  # signal handlers can only be set from the main thread (once is enough)
        return
    old = {}
    for s in SIGNALS:
        prev = signal.getsignal(s)
        if prev is signal.SIG_IGN:
            continue  # ignored on purpose (nohup ignores SIGHUP, `cmd &` SIGINT): stays ignored
        old[s] = prev
        signal.signal(s, _handler)
    _active[0] += 1
    try:
        yield
    finally:
        _active[0] -= 1
        for s, prev in old.items():
            signal.signal(s, prev)
        _pending.clear()


def stop_on_signals(fn: F) -> F:
    """Decorator: while ``fn`` runs, SIGINT, SIGTERM and SIGHUP raise :class:`Stopped`, and a
    ``BrokenPipeError`` (the output closed) becomes ``Stopped(SIGPIPE)``."""

    @functools.wraps(fn)
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        with _installed():
            try:
                return fn(*args, **kwargs)
            except BrokenPipeError:
                raise Stopped(signal.SIGPIPE) from None

    return wrapper  # type: ignore[return-value]


@contextlib.contextmanager
def deferred() -> Iterator[None]:
    """Hold stop signals until the block ends (then the first one is raised)."""
    _depth[0] += 1
    try:
        yield
    finally:
        _depth[0] -= 1
    if _depth[0] == 0 and _pending:
        signum = _pending[0]
        _pending.clear()
        raise Stopped(signum)


def stop_message(e: BaseException, it: int, last_saved: int | None, run_dir: Path) -> str:
    """What a stopped run prints: where it stopped and how to resume it."""
    signum = signum_of(e)
    what = "interrupted" if signum == signal.SIGINT else f"stopped by {signal_name(signum)}"
    if last_saved is None:
        return f"{what} in iteration {it}, before the first checkpoint: nothing was kept"
    return (
        f"{what} in iteration {it}; run folder {run_dir} holds {last_saved} "
        f"iterations; resume with: optexp train --resume {run_dir}"
    )
