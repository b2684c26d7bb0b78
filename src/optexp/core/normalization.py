"""Running observation normalization (mean/std over all samples seen, clipped)."""

from __future__ import annotations

from typing import Any

import numpy as np


class RunningNormalizer:
    """Normalizes ``x [B, *shape]`` by the running mean and variance (per entry) of every row
    seen so far.

    Every strong published TRPO result uses this (ANCHORS.md); it is part of the policy, so it is
    saved in checkpoints and applied at evaluation. Statistics are kept as float64 sums (two
    reductions per update, cheap enough to run on every vector step).
    """

    def __init__(
        self, dim: int | tuple[int, ...], *, clip: float = 10.0, eps: float = 1e-8
    ) -> None:
        self.sum = np.zeros(dim)
        self.sumsq = np.zeros(dim)
        self.count = 0.0
        self.clip = clip
        self.eps = eps
        self._cache: tuple[np.ndarray, np.ndarray] | None = None

    @property
    def mean(self) -> np.ndarray:
        return self.sum / max(self.count, 1.0)

    @property
    def var(self) -> np.ndarray:
        if self.count < 2:
            return np.ones_like(self.sum)
        m = self.sum / self.count
        return np.maximum(self.sumsq / self.count - m * m, 0.0)

    def update(self, x: np.ndarray) -> None:
        """Fold a batch ``[B, D]`` into the running statistics."""
        self.sum += x.sum(0)
        self.sumsq += np.einsum("bd,bd->d", x, x) if x.ndim == 2 else (x * x).sum(0)
        self.count += x.shape[0]
        self._cache = None

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``[B, D] -> [B, D]`` float32, standardized and clipped to ±clip."""
        if self._cache is None:
            self._cache = (self.mean, 1.0 / np.sqrt(self.var + self.eps))
        mean, inv_std = self._cache
        z = (x - mean) * inv_std
        return np.clip(z, -self.clip, self.clip, out=z).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {
            "sum": self.sum.copy(),
            "sumsq": self.sumsq.copy(),
            "count": self.count,
            "clip": self.clip,
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.sum = np.array(s["sum"], dtype=np.float64)
        self.sumsq = np.array(s["sumsq"], dtype=np.float64)
        self.count = float(s["count"])
        self.clip = float(s["clip"])
        self._cache = None


class Identity:
    """The no-op normalizer: float32 pass-through; uint8 frames stay uint8 (the network
    scales them, :mod:`optexp.models.cnn`)."""

    def update(self, x: np.ndarray) -> None:
        pass

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x)
        return x if x.dtype == np.uint8 else x.astype(np.float32, copy=False)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        pass


Normalizer = RunningNormalizer | Identity
