"""``train(config)``: any registered algorithm's loop, logged and resumable from any iteration.

The trainer knows no algorithm: it builds the environment and ``--algo``'s class
(:mod:`optexp.algos`) and calls its ``iteration()`` (for the policy-gradient family: sample with
π_θi → V_φi(s) → advantages → policy step with V_φi → value fit to φ_i+1, sec. 4.6.1).
 Each
iteration writes one progress row and an atomic checkpoint. Every piece of state
the next iteration depends on (parameters, optimizer moments, normalizer, environment physics
and every RNG) lives in the checkpoint, so a resumed run continues bit for bit.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from optexp.config import ConfigError, TrainConfig, make_config
from optexp.core.guards import NonFiniteError, check_params_finite
from optexp.run import run_dir as rd
from optexp.run.build import Components, build
from optexp.run.checkpoint import load_latest, save_checkpoint, set_aside_newer
from optexp.run.logger import RunLogger, columns_for, progress_prefix, read_progress
from optexp.run.resume import (
    apply_resume_overrides,
    check_consistent,
    finished_reason,
    record_changes,
)
from optexp.run.signals import deferred, signum_of, stop_message, stop_on_signals


def iteration(c: Components) -> dict[str, float]:
    """One iteration of the algorithm; its progress row without the counters, plus
    ``batch_steps`` (the environment steps it took)."""
    stats = c.algo.iteration()
    row = stats.row()
    row["batch_steps"] = float(stats.env_steps)
    return row


@dataclass
class RunResult:
    """What :func:`train` returns.

    Attributes:
        run_dir: the run folder.
        rows: its progress rows.
        status: ``"completed"`` (all iterations), ``"target_reached"`` (stopped at
            ``target_return``), ``"budget_reached"`` (stopped at ``max_env_steps``) or
            ``"already_finished"`` (a resume with nothing left to do).
    """

    run_dir: Path
    rows: list[dict[str, float]] = field(default_factory=list)
    status: str = "completed"

    @property
    def final_return(self) -> float:
        vals = [r["return_mean"] for r in self.rows if not math.isnan(r["return_mean"])]
        return vals[-1] if vals else math.nan


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C, SIGTERM, SIGHUP or a closed output pipe during :func:`train`; ``message`` names
    the run folder and the resume command, ``signum`` the signal (:mod:`optexp.run.signals`)."""

    def __init__(self, message: str, signum: int = 2) -> None:
        super().__init__(message)
        self.message = message
        self.signum = signum


@stop_on_signals
def train(
    config: TrainConfig | None = None,
    *,
    resume: str | Path | None = None,
    config_file: str | Path | None = None,
    **overrides: Any,
) -> RunResult:
    """Train a policy; returns the run folder and its rows.

    Args:
        config: a full config; or build one from ``config_file`` and keyword ``overrides``
            (any :class:`~optexp.config.TrainConfig` field, e.g. ``env="Hopper-v5"``, or
            ``env=<callable returning a gymnasium.Env>``).
        resume: a run folder to continue from its newest good checkpoint. Its config.json is
            used; ``overrides`` may change only :data:`optexp.run.resume.RESUMABLE` fields
            (e.g. ``iters`` to extend the run); others must equal the saved values.

    Nothing is written before the environment and networks are built, and a start that fails
    before its first checkpoint removes what it wrote. The folder is locked while the run lives.
    """
    if resume is not None:
        if config is not None or config_file is not None:
            raise ConfigError(
                "--config cannot be combined with --resume: a resumed run uses its config.json"
            )
        return _resume(Path(resume), overrides)
    if config is not None:
        cfg = dataclasses.replace(config, **overrides) if overrides else config
        cfg = dataclasses.replace(cfg).validate()  # a copy: the caller's object is left alone
    else:
        cfg = make_config(overrides, config_file)
    run_dir = Path(cfg.out) if cfg.out else rd.default_run_dir(cfg.env, cfg.algo, cfg.seed)
    rd.check_new_run_dir(run_dir)
    cfg.out = str(run_dir)
    if cfg.torch_threads > 0:
        torch.set_num_threads(cfg.torch_threads)
    c = build(cfg)  # a bad env, a missing dependency or an unsupported space fails here
    created, parents = not run_dir.exists(), rd.missing_parents(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        lock = rd.RunLock(run_dir=run_dir).acquire()
    except BaseException as e:
        c.env.close()
        rd.remove_empty(parents)
        if isinstance(e, OSError):
            raise ConfigError(f"cannot create run folder {str(run_dir)!r}: {e.strerror}") from None
        raise
    wrote = False
    try:
        rd.check_new_run_dir(run_dir)  # again, under the lock: another start may have won
        wrote = True
        rd.write_config_json(run_dir, cfg.to_dict())
        return _loop(c, run_dir, 0, 0, 0.0, new_run=True)
    except BaseException:
        c.env.close()  # (a second close is a no-op)
        if wrote and not any((run_dir / "checkpoints").glob("iter-*.pt")):
            rd.remove_new_run(run_dir, created)  # only what this start wrote
        elif created and not wrote:
            (run_dir / rd.LOCK).unlink(missing_ok=True)
            with contextlib.suppress(OSError):
                run_dir.rmdir()
        rd.remove_empty(parents)  # and the empty folders above it that this start made
        raise
    finally:
        lock.release()


def _resume(run_dir: Path, overrides: dict[str, Any]) -> RunResult:
    rd.check_run_dir(run_dir, "resume")
    lock = rd.RunLock(run_dir=run_dir).acquire()
    try:
        saved = rd.read_config_json(run_dir)
        read_progress(run_dir / "progress.csv")  # a damaged file is refused before any write
        loaded = load_latest(run_dir)
        cfg = check_consistent(run_dir, saved, loaded)
        saved_target = cfg.target_return
        cfg, changes = apply_resume_overrides(run_dir, cfg, overrides, log=False)
        if loaded is None:
            sys.stderr.write(
                f"optexp: {run_dir} has no checkpoint yet: starting it again from iteration 0\n"
            )
            start, steps, wall, stopped = 0, 0, 0.0, None
        else:
            st = loaded.state
            start, steps, wall = st["next_iter"], st["env_steps"], st["wall_time"]
            stopped = st.get("stopped")
            progress_prefix(run_dir / "progress.csv", start)  # missing or short: refused
        why = finished_reason(cfg, start, stopped, saved_target, steps)
        if why is not None:
            # nothing would use them: refuse rather than record a no-op (--progress only says
            # how this command shows a run, and a finished run shows nothing)
            changes = [ch for ch in changes if not ch.startswith("progress ")]
            if changes:
                raise ConfigError(
                    f"run {run_dir} is already finished ({why}); {'; '.join(changes)} would not "
                    "continue it, so nothing was changed"
                )
            print(f"run {run_dir} is already finished ({why})")
            return RunResult(run_dir, read_progress(run_dir / "progress.csv"), "already_finished")
        record_changes(run_dir, changes)
        if loaded is not None:
            set_aside_newer(run_dir, loaded.path)
        rd.write_config_json(run_dir, cfg.to_dict())
        if cfg.torch_threads > 0:
            torch.set_num_threads(cfg.torch_threads)
        c = build(cfg)
        if loaded is not None:
            c.load_state_dict(loaded.state["components"])
            torch.set_rng_state(loaded.state["torch_rng"])
        return _loop(c, run_dir, start, steps, wall, new_run=False)
    finally:
        lock.release()


def _loop(
    c: Components, run_dir: Path, start_iter: int, env_steps: int, wall: float, new_run: bool
) -> RunResult:
    """Iterations ``start_iter .. iters-1``: one progress row and (every k) one checkpoint each."""
    cfg = c.config
    status = "completed"
    last_saved = start_iter if not new_run else None
    budget_step = 0
    if cfg.total_steps is not None:
        if c.max_steps is None:
            raise ConfigError(
                f"--total-steps needs a bound on one iteration's steps, but {cfg.env} has no "
                f"time limit and --algo {cfg.algo} runs whole episodes: use --iters"
            )
        budget_step = c.max_steps
    logger = RunLogger(
        run_dir=run_dir,
        total_iters=cfg.iters
        if not budget_step
        else min(cfg.iters, -(-cfg.total_steps // budget_step)),
        columns=columns_for(c.algo),
        start_iter=start_iter,
        show=cfg.progress,
        start_step=env_steps,
    )
    it = start_iter
    try:
        for it in range(start_iter, cfg.iters):
            if cfg.total_steps is not None and env_steps + budget_step > cfg.total_steps:
                break  # the next iteration could pass the step budget
            t0 = time.perf_counter()
            try:
                # numpy's NaN/inf warnings would print before the guards' one-line error
                with np.errstate(all="ignore"):
                    stats = iteration(c)
                check_params_finite(c.modules())
            except NonFiniteError as e:
                kept = (
                    f"the last good checkpoint ({last_saved} iterations done) is kept"
                    if last_saved is not None
                    else "no checkpoint had been written yet"
                )
                raise NonFiniteError(
                    f"iteration {it} ({cfg.env}): {e}; training stopped, {kept}"
                ) from None
            wall += time.perf_counter() - t0
            n = int(stats.pop("batch_steps"))
            env_steps += n
            busy = stats["time_sampling"] + stats["time_policy"] + stats["time_value"]
            row = {
                "iteration": it,
                "env_steps": env_steps,
                "wall_time": wall,
                **stats,
                "steps_per_second": n / busy,
            }
            logger.log(row)
            last = it + 1 == cfg.iters or (
                cfg.total_steps is not None and env_steps + budget_step > cfg.total_steps
            )
            reached = cfg.target_return is not None and row["return_mean"] >= cfg.target_return
            spent = cfg.max_env_steps is not None and env_steps >= cfg.max_env_steps
            if (it + 1) % cfg.checkpoint_every == 0 or last or reached or spent:
                with deferred():  # a stop never lands between a checkpoint and its checksum
                    save_checkpoint(
                        run_dir,
                        it + 1,
                        {
                            "next_iter": it + 1,
                            "env_steps": env_steps,
                            "wall_time": wall,
                            "components": c.state_dict(),
                            "torch_rng": torch.get_rng_state(),
                            "config": cfg.to_dict(),
                            "stopped": "target_return"
                            if reached
                            else "max_env_steps"
                            if spent
                            else None,
                        },
                        keep=cfg.keep_checkpoints,
                    )
                    last_saved = it + 1
            if reached:
                status = "target_reached"
                break
            if spent:
                status = "budget_reached"
                break
    except (KeyboardInterrupt, BrokenPipeError) as e:
        with contextlib.suppress(BrokenPipeError):
            logger.close()  # stop the progress bar before the message
        msg = stop_message(e, it, last_saved, run_dir)
        sys.stderr.write(f"optexp: {msg}\n")
        raise RunInterrupted(msg, signum_of(e)) from None
    finally:
        with contextlib.suppress(BrokenPipeError):
            logger.close()
        c.env.close()
    rows = read_progress(run_dir / "progress.csv")
    try:
        from optexp.run.plots import plot_runs

        plot_runs([run_dir], run_dir / "learning_curve.png", title=f"{cfg.env} {cfg.algo}")
    except Exception as e:  # a plot must never lose a finished run
        print(f"warning: could not plot the learning curve: {e}")
    return RunResult(run_dir, rows, status)
