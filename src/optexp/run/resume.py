"""Resume rules: which flags may change, and config.json against the checkpoint's config.

A resumed run continues the run that was started, so only the fields in :data:`RESUMABLE`
may change (each change is written to config.json and logged in ``changes.log``); any other
flag must equal the saved value or the resume is refused with one line naming it.
"""

from __future__ import annotations

import datetime
from pathlib import Path
from typing import Any

from optexp.config import (
    FIELD_NAMES,
    RESUMABLE,
    ConfigError,
    TrainConfig,
    _coerce,
    config_from_dict,
)
from optexp.run.checkpoint import Loaded

# RESUMABLE: the fields declared ``resumable`` in their options (optexp.options.option): they
# do not change what the next iteration computes.
_IGNORED = ("out",)  # the folder may have been moved


def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def check_consistent(run_dir: Path, saved: dict[str, Any], loaded: Loaded | None) -> TrainConfig:
    """The run's config from config.json, refused if it disagrees with the checkpoint's."""
    where = repr(str(run_dir / "config.json"))
    cfg = config_from_dict(saved, where)
    cfg.out = str(run_dir)
    if loaded is None:
        return cfg
    ck = config_from_dict(loaded.state["config"], f"checkpoint {loaded.path.name}")
    a, b = cfg.to_dict(), ck.to_dict()
    for name in FIELD_NAMES:
        if name in RESUMABLE or name in _IGNORED:
            continue
        if a[name] != b[name]:
            raise ConfigError(
                f"{where} disagrees with checkpoint {loaded.path.name} on {name} "
                f"(config.json {a[name]!r}, checkpoint {b[name]!r}): restore config.json, or "
                "start a new run to change it"
            )
    return cfg


def apply_resume_overrides(
    run_dir: Path, cfg: TrainConfig, overrides: dict[str, Any], log: bool = True
) -> tuple[TrainConfig, list[str]]:
    """Apply the changeable overrides; refuse the others unless equal to the saved value.

    Returns the new config and the changes (``"iters 50 -> 80"``, derived ones included), which
    are appended to ``changes.log`` if ``log`` (the trainer records them only once it is sure
    to apply them: :func:`record_changes`).
    """
    unknown = [k for k in overrides if k not in FIELD_NAMES]
    if unknown:
        raise ConfigError(f"unknown config key {unknown[0]!r}")
    if "iters" in overrides and "total_steps" in overrides:
        raise ConfigError("give iters or total_steps, not both")
    refused: list[str] = []
    new = cfg.to_dict()
    for k, v in overrides.items():
        if k == "out":
            if Path(str(v)).absolute() != run_dir.absolute():
                refused.append(k)
            continue
        value = _coerce(k, v)
        old = new[k]
        if isinstance(old, list):
            old = tuple(old)
        if value == old:
            continue
        if k not in RESUMABLE:
            refused.append(k)
            continue
        new[k] = value
    if refused:
        allowed = ", ".join(_flag(k) for k in RESUMABLE)
        raise ConfigError(
            f"cannot change {', '.join(_flag(k) for k in refused)} when resuming {run_dir} (it "
            f"continues its saved config); allowed: {allowed}"
        )
    if "iters" in overrides and new["iters"] != cfg.iters:
        new["total_steps"] = None  # an explicit iteration count replaces a step budget
    # the saved config was checked when the run was made; flags it ignores stay as saved
    out = TrainConfig(**{k: _coerce(k, v) for k, v in new.items()}).validate(check_inert=False)
    # every field that changed, the derived ones too (total_steps sets iters; iters clears
    # total_steps), so changes.log and config.json say the same
    a, b = cfg.to_dict(), out.to_dict()
    changes = [f"{k} {a[k]!r} -> {b[k]!r}" for k in FIELD_NAMES if a[k] != b[k]]
    if changes and log:
        record_changes(run_dir, changes)
    return out, changes


def record_changes(run_dir: Path, changes: list[str]) -> None:
    """Append the applied ``changes`` to ``changes.log`` (one timestamped line) and say so."""
    if not changes:
        return
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
    with (run_dir / "changes.log").open("a") as f:
        f.write(f"{stamp} resume: {'; '.join(changes)}\n")
    print(f"resuming {run_dir} with {'; '.join(changes)} (logged in changes.log)")


def finished_reason(
    cfg: TrainConfig, start: int, stopped: str | None, saved_target: float | None, steps: int = 0
) -> str | None:
    """Why a run that has done ``start`` iterations has nothing left to do under ``cfg``, or
    ``None`` if it continues.

    A run stopped by its ``target_return`` continues only when the target is changed (``none``
    clears it): with the same target its last return already meets it. ``steps`` is the
    environment steps done (a run whose ``max_env_steps`` is spent is finished).
    """
    if stopped == "target_return" and cfg.target_return == saved_target:
        return (
            f"it reached target_return {saved_target} at iteration {start - 1}; to continue "
            "it, resume with --target-return none (or a higher target)"
            + (" and a larger --iters or --total-steps" if start >= cfg.iters else "")
        )
    if cfg.max_env_steps is not None and steps >= cfg.max_env_steps:
        return (
            f"{steps} environment steps reach max_env_steps {cfg.max_env_steps}; it cannot be "
            "continued (max_env_steps is part of the run's setting)"
        )
    if start >= cfg.iters:
        return (
            f"{start} of {cfg.iters} iterations done; to continue it, resume with a larger "
            "--iters or --total-steps"
        )
    return None
