"""Safe, verified, atomic checkpoints.

* Loading never runs code from the file: ``torch.load(weights_only=True)``. The state is stored
  as tensors and plain Python values only (numpy arrays become tagged tensors, see
  :func:`encode`), so no numpy type has to be allow-listed.
* Each checkpoint ``checkpoints/iter-000012.pt`` has a ``.sha256`` beside it, verified on load;
  the last ``keep`` are kept, and a truncated, empty, bit-flipped or garbage newest checkpoint
  is reported (one line) and the previous good one is used.
* Every file is written atomically (temporary file, fsync, rename) with the permissions a plain
  ``open()`` would give (``0666 & ~umask``), not ``mkstemp``'s 0600.
"""

from __future__ import annotations

import hashlib
import io
import os
import re
import sys
import tempfile
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from optexp.errors import CheckpointError

CHECKPOINT_DIR = "checkpoints"
_NAME = re.compile(r"^iter-(\d{6,})\.pt$")
_ND = "__ndarray__"


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temporary file in the same folder, fsync and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    try:  # make the rename itself durable
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:
        pass


def encode(obj: Any) -> Any:
    """Replace numpy arrays and scalars by tensors / Python numbers, recursively.

    Arrays become ``{"__ndarray__": tensor}`` so :func:`decode` gives back an ``np.ndarray`` of
    the same dtype and bits.
    """
    if isinstance(obj, np.ndarray):
        if obj.dtype == object:
            raise TypeError("object arrays cannot be stored in a checkpoint")
        return {_ND: torch.from_numpy(np.ascontiguousarray(obj).copy())}
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, dict):
        return {k: encode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [encode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(encode(v) for v in obj)
    return obj


def decode(obj: Any) -> Any:
    """Inverse of :func:`encode`."""
    if isinstance(obj, dict):
        if len(obj) == 1 and _ND in obj:
            return obj[_ND].numpy()
        return {k: decode(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    if isinstance(obj, tuple):
        return tuple(decode(v) for v in obj)
    return obj


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def checkpoint_path(run_dir: Path, next_iter: int) -> Path:
    return Path(run_dir) / CHECKPOINT_DIR / f"iter-{next_iter:06d}.pt"


def list_checkpoints(run_dir: Path) -> list[Path]:
    """The run's checkpoint files, newest (highest iteration) first."""
    d = Path(run_dir) / CHECKPOINT_DIR
    if not d.is_dir():
        return []
    found = [(int(m.group(1)), p) for p in d.iterdir() if (m := _NAME.match(p.name))]
    return [p for _, p in sorted(found, reverse=True)]


def save_checkpoint(run_dir: Path, next_iter: int, state: dict[str, Any], keep: int = 3) -> Path:
    """Write ``state`` as ``iter-<next_iter>.pt`` with its checksum; keep the newest ``keep``."""
    buf = io.BytesIO()
    torch.save(encode(state), buf)
    data = buf.getvalue()
    path = checkpoint_path(run_dir, next_iter)
    # the checksum first: a kill between the two writes leaves an orphan .sha256 (ignored: only
    # iter-*.pt files are listed), never a checkpoint without its checksum
    atomic_write_bytes(path.with_name(path.name + ".sha256"), (_sha256(data) + "\n").encode())
    atomic_write_bytes(path, data)
    for old in list_checkpoints(run_dir)[keep:]:
        old.unlink(missing_ok=True)
        old.with_name(old.name + ".sha256").unlink(missing_ok=True)
    return path


def read_checkpoint(path: Path) -> dict[str, Any]:
    """Load one checkpoint file, verifying its checksum; raise :class:`CheckpointError`."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise CheckpointError(f"cannot read checkpoint {str(path)!r}: {e.strerror}") from None
    sidecar = path.with_name(path.name + ".sha256")
    try:
        expected = sidecar.read_text(errors="replace").strip()
    except OSError:
        raise CheckpointError(f"checkpoint {str(path)!r} has no checksum file") from None
    if _sha256(data) != expected:
        kind = "empty" if not data else "corrupt (checksum mismatch)"
        raise CheckpointError(f"checkpoint {str(path)!r} is {kind}")
    try:
        with warnings.catch_warnings():  # torch warns about foreign pickle protocols
            warnings.simplefilter("ignore")
            state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError for anything but tensors and plain values
        raise CheckpointError(
            f"checkpoint {str(path)!r} is not a safe optexp checkpoint (refused to unpickle: "
            f"{_reason(e)})"
        ) from None
    if not isinstance(state, dict) or "next_iter" not in state:
        raise CheckpointError(f"checkpoint {str(path)!r} is not an optexp checkpoint")
    m = _NAME.match(path.name)
    if m is not None and int(m.group(1)) != state["next_iter"]:
        raise CheckpointError(
            f"checkpoint {str(path)!r} holds the state after {state['next_iter']} iterations, "
            f"not {int(m.group(1))} (renamed or copied by hand)"
        )
    return decode(state)


def _reason(e: Exception) -> str:
    """The informative line of torch's (long) weights-only refusal."""
    text = str(e)
    if "WeightsUnpickler error:" in text:
        text = text.split("WeightsUnpickler error:", 1)[1]
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    first = lines[0] if lines else type(e).__name__
    return first.split(" was not an allowed global")[0][:160]


def set_aside_newer(run_dir: Path, loaded: Path) -> list[str]:
    """Rename the checkpoints newer than ``loaded`` (damaged, or copied in by hand: a resume
    skipped them) to ``<name>.skipped``, so they neither shadow the run's new checkpoints nor
    count against ``keep``; returns their names (a warning line each is printed)."""
    m = _NAME.match(Path(loaded).name)
    if m is None:
        return []
    moved = []
    for p in list_checkpoints(run_dir):
        k = _NAME.match(p.name)
        if k is not None and int(k.group(1)) > int(m.group(1)):
            for q in (p, p.with_name(p.name + ".sha256")):
                if q.exists():
                    os.replace(q, q.with_name(q.name + ".skipped"))
            sys.stderr.write(
                f"optexp: warning: set aside {p.name} (newer than {Path(loaded).name}, which this "
                f"resume continues) as {p.name}.skipped\n"
            )
            moved.append(p.name)
    return moved


@dataclass(frozen=True, kw_only=True)
class Loaded:
    """A verified checkpoint: its file and its decoded state."""

    path: Path
    state: dict[str, Any]


def load_latest(run_dir: Path, warn: bool = True) -> Loaded | None:
    """The newest checkpoint that verifies, or ``None`` if the run has none at all.

    A newer file that fails verification is reported on stderr (one line each) and skipped.
    Raises :class:`CheckpointError` if there are checkpoints but none verifies.
    """
    paths = list_checkpoints(run_dir)
    legacy = Path(run_dir) / CHECKPOINT_DIR / "latest.pt"
    if not paths and legacy.exists():
        raise CheckpointError(
            f"{str(run_dir)!r} was written by an older optexp (checkpoints/latest.pt, a full "
            "pickle that cannot be loaded safely): it cannot be resumed or loaded; retrain it"
        )
    errors: list[str] = []
    for p in paths:
        try:
            state = read_checkpoint(p)
        except CheckpointError as e:
            errors.append(str(e))
            continue
        if warn and errors:
            for msg in errors:
                sys.stderr.write(f"optexp: warning: {msg}; using {p.name} instead\n")
        return Loaded(path=p, state=state)
    if errors:
        raise CheckpointError(f"no usable checkpoint in {str(run_dir)!r}: {errors[0]}")
    return None
