"""SIGTERM and SIGHUP stop a run like Ctrl-C; a closed output pipe too (issue 23, items 4, 7).

Each case runs ``optexp train`` as a real process, stops it mid-run, and checks the one-line
message, the exit status ``128 + signal``, that the checkpoints verify, and that resuming gives
the run that was never stopped, bit for bit.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

import optexp
from optexp.run import signals
from optexp.run.checkpoint import list_checkpoints, load_latest, read_checkpoint
from optexp.run.logger import is_timing, read_progress

TESTS = Path(__file__).parent
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS.parent / "src"), str(TESTS)])}
ITERS = 10
STEPS = 1000  # ~0.1 s an iteration here: the stop lands while iterations remain
FLAGS = ["--steps-per-iter", str(STEPS), "--num-envs", "2", "--no-progress"]


def _strip(rows):
    return [{k: v for k, v in r.items() if not is_timing(k)} for r in rows]


def _as_from_a_terminal(ignore: tuple[int, ...] = ()) -> None:
    """The child's signal dispositions as a terminal job's, whatever the test runner inherited
    (under ``nohup`` SIGHUP arrives ignored, and a run keeps an ignored signal ignored)."""
    for sig in signals.SIGNALS:
        signal.signal(sig, signal.SIG_IGN if sig in ignore else signal.SIG_DFL)


def _start(
    d: Path, *extra: str, stdout=subprocess.DEVNULL, ignore: tuple[int, ...] = ()
) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "optexp.cli", "train", "--out", str(d), *FLAGS, *extra]
    return subprocess.Popen(
        cmd,
        stderr=subprocess.PIPE,
        stdout=stdout,
        text=True,
        env=ENV,
        preexec_fn=lambda: _as_from_a_terminal(ignore),
    )


def _wait_for_checkpoints(d: Path, n: int, proc: subprocess.Popen) -> None:
    deadline = time.time() + 90
    while time.time() < deadline and len(list_checkpoints(d)) < n and proc.poll() is None:
        time.sleep(0.02)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> list[dict]:
    d = tmp_path_factory.mktemp("ref") / "run"
    return _strip(
        optexp.train(out=str(d), iters=ITERS, steps_per_iter=STEPS, num_envs=2, progress=False).rows
    )


@pytest.mark.parametrize(("sig", "status"), [(signal.SIGTERM, 143), (signal.SIGHUP, 129)])
def test_stop_signal_mid_run_then_bit_exact_resume(sig, status, reference, tmp_path):
    d = tmp_path / "run"
    proc = _start(d, "--iters", str(ITERS), "--checkpoint-every", "1")
    _wait_for_checkpoints(d, 2, proc)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err
    lines = err.strip().splitlines()
    name = signal.Signals(sig).name
    assert len(lines) == 1 and lines[0].startswith(f"optexp: stopped by {name} in iteration"), err
    assert f"resume with: optexp train --resume {d}" in lines[0]
    for p in list_checkpoints(d):  # every checkpoint left has its checksum and verifies
        read_checkpoint(p)
    done = load_latest(d).state["next_iter"]
    assert 2 <= done < ITERS, "the stop came too late to test a resume"
    res = optexp.train(resume=d, progress=False)
    assert _strip(res.rows) == reference


def test_sigterm_before_the_first_checkpoint_leaves_nothing(tmp_path):
    d = tmp_path / "runs" / "x" / "run"
    # a big first batch: the signal lands in iteration 0
    proc = _start(d, "--iters", "3", "--steps-per-iter", "400000", "--num-envs", "2")
    deadline = time.time() + 90
    while time.time() < deadline and not (d / "config.json").exists():
        time.sleep(0.02)
    time.sleep(0.3)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    lines = err.strip().splitlines()
    assert lines == [
        "optexp: stopped by SIGTERM in iteration 0, before the first checkpoint: nothing was kept"
    ]
    assert not (tmp_path / "runs").exists()  # no run folder, and no empty parents it made


def test_closed_output_pipe_stops_like_a_signal(tmp_path):
    """``optexp train | head -2``: one message line, exit 141, the checkpoints intact."""
    d = tmp_path / "run"
    r, w = os.pipe()
    proc = _start(d, "--iters", "1000", "--progress", stdout=w)
    os.close(w)
    with os.fdopen(r, "rb") as out:
        out.readline()  # the header; then the reader goes away, as `head` does
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 141, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "stopped by a broken pipe in iteration" in lines[0], err
    assert "Traceback" not in err and "Exception ignored" not in err
    if list_checkpoints(d):
        for p in list_checkpoints(d):
            read_checkpoint(p)
        assert len(read_progress(d / "progress.csv")) >= load_latest(d).state["next_iter"]


def test_a_signal_inside_deferred_waits_for_the_block(monkeypatch):
    """The checkpoint and its checksum are written inside ``deferred()``: a signal that
    arrives there is raised only once both are written."""
    done = []
    before = signal.getsignal(signal.SIGTERM)  # SIG_DFL, or a handler an earlier test left

    @signals.stop_on_signals
    def work() -> None:
        with signals.deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            done.append("checkpoint")
            done.append("checksum")
        done.append("never")

    with pytest.raises(signals.Stopped) as e:
        work()
    assert done == ["checkpoint", "checksum"] and e.value.signum == signal.SIGTERM
    assert signal.getsignal(signal.SIGTERM) is before  # restored


def test_an_ignored_signal_stays_ignored():
    """Under ``nohup`` SIGHUP is ignored: a run must not start stopping on it."""
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)
    try:

        @signals.stop_on_signals
        def work() -> object:
            try:
                os.kill(os.getpid(), signal.SIGHUP)  # ignored: no Stopped
                time.sleep(0.05)
            except signals.Stopped:
                return "stopped"
            return signal.getsignal(signal.SIGHUP), signal.getsignal(signal.SIGTERM)

        got = work()
        assert got == (signal.SIG_IGN, signals._handler), got
    finally:
        signal.signal(signal.SIGHUP, old)


def test_a_run_started_under_nohup_ignores_sighup(tmp_path):
    """``nohup optexp train``: SIGHUP arrives ignored and stays ignored, so the run finishes."""
    d = tmp_path / "run"
    proc = _start(d, "--iters", "4", "--checkpoint-every", "1", ignore=(signal.SIGHUP,))
    _wait_for_checkpoints(d, 1, proc)
    proc.send_signal(signal.SIGHUP)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert load_latest(d).state["next_iter"] == 4
