"""Frame storage for stacked-frame observations (Atari, sec. 3.8.2): each frame once a batch.

An environment whose observations are stacks of its last ``S`` frames (``[N, S, H, W]``, oldest
first; :attr:`frame_stack` on the vector env) adds one frame a step. :class:`FrameRecorder`
keeps that frame and the indices of the ``S`` frames of each observation, so a batch of ``T``
steps of ``N`` environments holds about ``(T + S) · N`` frames instead of the ``2 · T · N · S`` of
stored ``obs`` and ``next_obs`` stacks (a 100K-step Atari batch: 0.7 GB instead of 5.6 GB).

The batch starts from the current observations' ``S`` frames (their first ``S − 1`` are the
ones carried over from the previous batch); after a step, the reached stack of each copy is its
previous stack shifted by one plus the new frame, and a copy that was reset starts from all
``S`` frames of its reset observation. The shift is checked on every step against the stacks the
environment returned (a backend that stacks otherwise raises instead of giving wrong
observations).
"""

from __future__ import annotations

import numpy as np
import torch

from optexp.data import FrameStacks
from optexp.errors import EnvError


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
    """

    def __init__(self, *, first_obs: np.ndarray, steps: int) -> None:
        n, s, h, w = first_obs.shape
        self.n, self.s, self.steps = n, s, steps
        # the first stacks, one new frame per step and copy, and room for a few resets (grown
        # if a batch has more)
        self.frames = np.empty(((steps + s) * n + 2 * s * n, h, w), np.uint8)
        self.count = 0
        self.obs_index = np.empty((steps, n, s), np.int64)
        self.next_index = np.empty((steps, n, s), np.int64)
        self.current = self._append(first_obs.reshape(n * s, h, w)).reshape(n, s)
        self.t = 0

    def _append(self, frames: np.ndarray) -> np.ndarray:
        k = frames.shape[0]
        if self.count + k > self.frames.shape[0]:
            size = self.frames.shape[0] + max(k, 4 * self.s * self.n)
            grown = np.empty((size, *frames.shape[1:]), np.uint8)
            grown[: self.count] = self.frames[: self.count]
            self.frames = grown
        self.frames[self.count : self.count + k] = frames
        idx = np.arange(self.count, self.count + k, dtype=np.int64)
        self.count += k
        return idx

    def record(self, reached: np.ndarray, obs: np.ndarray, done: np.ndarray) -> None:
        """Record one vector step: ``reached [N, S, H, W]`` the stacks the step reached (before
        any reset: ``final_obs``), ``obs`` the stacks the next step acts on (reset ones where
        ``done [N]``).

        Raises:
            EnvError: a reached stack is not the previous one shifted by a frame.
        """
        t = self.t
        if t >= self.steps:
            raise RuntimeError(f"FrameRecorder holds {self.steps} steps")
        cur = self.current
        self.obs_index[t] = cur
        if self.s > 1 and not np.array_equal(self.frames[cur[:, 1:]], reached[:, :-1]):
            bad = [i for i in range(self.n)
                   if not np.array_equal(self.frames[cur[i, 1:]], reached[i, :-1])]  # fmt: skip
            raise EnvError(
                f"frame storage: the stacks of copies {bad} at step {t} are not the previous "
                "stacks shifted by one frame; this environment cannot use frame storage"
            )
        new = self._append(reached[:, -1])
        nxt = np.concatenate([cur[:, 1:], new[:, None]], axis=1)
        self.next_index[t] = nxt
        if done.any():
            nxt = nxt.copy()
            for i in np.flatnonzero(done):
                nxt[i] = self._append(obs[i])  # a reset stack: all S frames
        self.current = nxt
        self.t += 1

    def stacks(self) -> tuple[FrameStacks, FrameStacks]:
        """``(obs, next_obs)``, each ``[T, N, S, H, W]`` as :class:`FrameStacks` sharing the
        frames (``T`` = the steps recorded)."""
        frames = torch.from_numpy(self.frames[: self.count])
        t = self.t
        return (
            FrameStacks(frames=frames, index=torch.from_numpy(self.obs_index[:t])),
            FrameStacks(frames=frames, index=torch.from_numpy(self.next_index[:t])),
        )
