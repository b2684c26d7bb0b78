"""Running observation normalization (mean/std over all samples seen, clipped)."""

from __future__ import annotations

from typing import Any

import numpy as np


class RunningNormalizer:
    """Normalizes ``x [B, D]`` by a running mean and variance (Chan et al.'s parallel update).

    Every strong published TRPO result uses this (ANCHORS.md); it is part of the policy, so it is
    saved in checkpoints and applied at evaluation.
    """

    def __init__(self, dim: int, clip: float = 10.0, eps: float = 1e-8) -> None:
        self.mean = np.zeros(dim)
        self.var = np.ones(dim)
        self.count = eps
        self.clip = clip
        self.eps = eps

    def update(self, x: np.ndarray) -> None:
        """Fold a batch ``[B, D]`` into the running statistics."""
        b = x.shape[0]
        b_mean = x.mean(0)
        b_var = x.var(0)
        delta = b_mean - self.mean
        tot = self.count + b
        self.mean = self.mean + delta * b / tot
        m2 = self.var * self.count + b_var * b + delta**2 * self.count * b / tot
        self.var = m2 / tot
        self.count = tot

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``[B, D] -> [B, D]`` float32, standardized and clipped to ±clip."""
        z = (x - self.mean) / np.sqrt(self.var + self.eps)
        return np.clip(z, -self.clip, self.clip).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {
            "mean": self.mean.copy(),
            "var": self.var.copy(),
            "count": self.count,
            "clip": self.clip,
        }

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.mean = np.array(s["mean"])
        self.var = np.array(s["var"])
        self.count = float(s["count"])
        self.clip = float(s["clip"])


class Identity:
    """The no-op normalizer: float32 pass-through."""

    def update(self, x: np.ndarray) -> None:
        pass

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.asarray(x, dtype=np.float32)

    def state_dict(self) -> dict[str, Any]:
        return {}

    def load_state_dict(self, s: dict[str, Any]) -> None:
        pass


Normalizer = RunningNormalizer | Identity
