"""Frame storage for stacked-frame observations (Atari, sec. 3.8.2): each frame once a batch.

An environment whose observations are stacks of its last ``S`` frames (``[N, S, H, W]``, oldest
first; :attr:`frame_stack` on the vector env) adds one frame a step. :class:`FrameRecorder`
keeps that frame and the indices of the ``S`` frames of each observation, so a batch of ``T``
steps of ``N`` environments holds about ``(T + S) · N`` frames instead of the ``2 · T · N · S`` of
stored ``obs`` and ``next_obs`` stacks (a 100K-step Atari batch: 0.7 GB instead of 5.6 GB).

The batch starts from the current observations' ``S`` frames (their first ``S − 1`` are the
ones carried over from the previous batch); after a step, the reached stack of each copy is its
previous stack shifted by one plus the new frame, and a copy that was reset starts from all
``S`` frames of its reset observation. The shift is checked against the stacks the environment
returned (the whole stack on a batch's first step, the newest carried frame on every step): a
backend that stacks otherwise raises instead of giving wrong observations.
"""

from __future__ import annotations

import sys

import numpy as np
import torch

from optexp.data import FrameStacks
from optexp.errors import EnvError


def reusable(buffer: np.ndarray | None, held_by_caller: int = 1) -> np.ndarray | None:
    """``buffer`` if no object but the caller's ``held_by_caller`` references holds it (no
    tensor or view of an earlier batch is alive: each keeps a reference to it), else None."""
    if buffer is None:
        return None
    # getrefcount counts its own argument and this function's parameter
    return buffer if sys.getrefcount(buffer) <= held_by_caller + 2 else None


def frame_stack_of(env: object, obs: np.ndarray) -> int | None:
    """``S`` when ``env`` declares ``frame_stack = S`` and ``obs [N, S, H, W]`` is uint8 of that
    shape, else None (observations are then stored whole)."""
    s = getattr(env, "frame_stack", None)
    if not isinstance(s, int) or s < 1:
        return None
    if obs.dtype != np.uint8 or obs.ndim != 4 or obs.shape[1] != s:
        return None
    return s


class FrameRecorder:
    """Collects one batch's frames and the ``[T, N, S]`` indices of ``obs`` and ``next_obs``.

    Args:
        first_obs: ``[N, S, H, W]`` uint8, the observations the batch's first step acts on.
        steps: ``T``, the vector steps the batch will record.
        reuse: the ``frames`` array of an earlier recorder, written over if nothing else holds
            it (:func:`reusable`) and it is large enough: writing into memory already touched
            saves the page faults of a fresh buffer (a fifth of the sampler's Python time).
    """

    def __init__(
        self, *, first_obs: np.ndarray, steps: int, reuse: np.ndarray | None = None
    ) -> None:
        n, s, h, w = first_obs.shape
        self.n, self.s, self.steps = n, s, steps
        # the first stacks, one new frame per step and copy, and room for a reset stack every
        # 16 steps of each copy (pages never written cost no memory; grown by a quarter if a
        # batch has more: a copy of the frames)
        size = (steps + s) * n + s * n * (steps // 16 + 2)
        if reuse is not None and reuse.shape[0] >= size and reuse.shape[1:] == (h, w):
            self.frames = reuse
        else:
            self.frames = np.empty((size, h, w), np.uint8)
        self.count = 0
        self.obs_index = np.empty((steps, n, s), np.int64)
        self.next_index = np.empty((steps, n, s), np.int64)
        self.current = self._append(first_obs.reshape(n * s, h, w)).reshape(n, s)
        self.t = 0  # the steps recorded for every copy
        self._rows_done = np.zeros(n, np.int64)  # per copy: steps recorded

    def _append(self, frames: np.ndarray) -> np.ndarray:
        k = frames.shape[0]
        if self.count + k > self.frames.shape[0]:
            size = self.frames.shape[0] + max(k, self.frames.shape[0] // 4)
            grown = np.empty((size, *frames.shape[1:]), np.uint8)
            grown[: self.count] = self.frames[: self.count]
            self.frames = grown
        self.frames[self.count : self.count + k] = frames
        idx = np.arange(self.count, self.count + k, dtype=np.int64)
        self.count += k
        return idx

    def record(
        self, t: int, rows: slice, reached: np.ndarray, obs: np.ndarray, done: np.ndarray
    ) -> None:
        """Record vector step ``t`` of the copies ``rows`` (m of them): ``reached [m, S, H, W]``
        the stacks the step reached (before any reset: ``final_obs``), ``obs`` the stacks the
        next step acts on (reset ones where ``done [m]``). Each copy's steps come in order.

        Raises:
            EnvError: a reached stack is not the previous one shifted by a frame.
        """
        if t >= self.steps or not (self._rows_done[rows] == t).all():
            raise RuntimeError(f"FrameRecorder: step {t} of copies {rows} out of order")
        cur = self.current[rows]
        self.obs_index[t, rows] = cur
        # the shift: the whole stack on a batch's first step, then the newest carried frame
        k = 1 if t == 0 else self.s - 1
        if self.s > 1 and not np.array_equal(self.frames[cur[:, k:]], reached[:, k - 1 : -1]):
            pairs = zip(cur, reached, strict=True)
            same = [np.array_equal(self.frames[c[k:]], r[k - 1 : -1]) for c, r in pairs]
            bad = [i + (rows.start or 0) for i, ok in enumerate(same) if not ok]
            raise EnvError(
                f"frame storage: the stacks of copies {bad} at step {t} are not the previous "
                "stacks shifted by one frame; this environment cannot use frame storage"
            )
        new = self._append(reached[:, -1])
        nxt = np.concatenate([cur[:, 1:], new[:, None]], axis=1)
        self.next_index[t, rows] = nxt
        for i in np.flatnonzero(done):
            nxt[i] = self._append(obs[i])  # a reset stack: all S frames
        self.current[rows] = nxt
        self._rows_done[rows] += 1
        self.t = int(self._rows_done.min())

    def stacks(self) -> tuple[FrameStacks, FrameStacks]:
        """``(obs, next_obs)``, each ``[T, N, S, H, W]`` as :class:`FrameStacks` sharing the
        frames (``T`` = the steps recorded)."""
        frames = torch.from_numpy(self.frames[: self.count])
        t = self.t
        return (
            FrameStacks(frames=frames, index=torch.from_numpy(self.obs_index[:t])),
            FrameStacks(frames=frames, index=torch.from_numpy(self.next_index[:t])),
        )
