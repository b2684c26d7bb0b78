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

    Until the first :meth:`sync` the statistics that normalize (the *acting* ones) are the
    running ones, updated on every call of :meth:`update`. After it they are frozen at the
    running ones of that moment and change only at the next :meth:`sync`, which the
    policy-gradient loop calls once an iteration (:func:`optexp.models.reparam.sync_preserving`), so
    that a change of statistics never changes the policy (``obs_norm_preserve``).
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
        # the acting statistics once frozen by sync(): (sum, sumsq, count); None: the running ones
        self._frozen: tuple[np.ndarray, np.ndarray, float] | None = None
        self._released = False  # live again after a sync (release)

    @property
    def mean(self) -> np.ndarray:
        """The running mean ``[*shape]`` (not necessarily the acting one: :meth:`stats`)."""
        return _moments(self.sum, self.sumsq, self.count)[0]

    @property
    def var(self) -> np.ndarray:
        """The running variance ``[*shape]`` (1 before two rows were seen)."""
        return _moments(self.sum, self.sumsq, self.count)[1]

    def update(self, x: np.ndarray) -> None:
        """Fold a batch ``[B, D]`` into the running statistics."""
        self.sum += x.sum(0)
        self.sumsq += np.einsum("bd,bd->d", x, x) if x.ndim == 2 else (x * x).sum(0)
        self.count += x.shape[0]
        if self._frozen is None:
            self._cache = None

    def stats(self) -> tuple[np.ndarray, np.ndarray]:
        """The acting statistics ``(mean, 1/sqrt(var + eps))``, float64 ``[*shape]`` each."""
        if self._cache is None:
            if self._frozen is None:
                mean, var = self.mean, self.var
            else:
                mean, var = _moments(*self._frozen)
            self._cache = (mean, 1.0 / np.sqrt(var + self.eps))
        return self._cache

    def sync(self) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
        """Freeze the acting statistics at the running ones; returns ``(old, new)`` acting
        statistics, each ``(mean, inv_std)``."""
        old = self.stats()
        self._frozen = (self.sum.copy(), self.sumsq.copy(), self.count)
        self._cache = None
        self._released = False
        return old, self.stats()

    @property
    def released(self) -> bool:
        """Whether :meth:`release` made the running statistics act again since the last
        :meth:`sync` (a batch now acts with live statistics that a sync had frozen before)."""
        return self._released

    def release(self) -> None:
        """Make the running statistics the acting ones again (updated on every :meth:`update`,
        as before the first :meth:`sync`); call it right after a :meth:`sync`, when the two
        are equal, so the acting statistics do not jump (``obs_norm_absorb=floor_live``)."""
        self._frozen = None
        self._cache = None
        self._released = True

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """``[B, D] -> [B, D]`` float32, standardized by the acting statistics, clipped."""
        mean, inv_std = self.stats()
        z = (x - mean) * inv_std
        return np.clip(z, -self.clip, self.clip, out=z).astype(np.float32)

    def state_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "sum": self.sum.copy(),
            "sumsq": self.sumsq.copy(),
            "count": self.count,
            "clip": self.clip,
        }
        if self._frozen is not None:
            out["frozen"] = {
                "sum": self._frozen[0].copy(),
                "sumsq": self._frozen[1].copy(),
                "count": self._frozen[2],
            }
        if self._released:
            out["released"] = True
        return out

    def load_state_dict(self, s: dict[str, Any]) -> None:
        self.sum = np.array(s["sum"], dtype=np.float64)
        self.sumsq = np.array(s["sumsq"], dtype=np.float64)
        self.count = float(s["count"])
        self.clip = float(s["clip"])
        f = s.get("frozen")
        self._frozen = (
            None
            if f is None
            else (
                np.array(f["sum"], dtype=np.float64),
                np.array(f["sumsq"], dtype=np.float64),
                float(f["count"]),
            )
        )
        self._released = bool(s.get("released", False))
        self._cache = None


def _moments(total: np.ndarray, sumsq: np.ndarray, count: float) -> tuple[np.ndarray, np.ndarray]:
    """``(mean, var)`` of sums as :attr:`RunningNormalizer.mean` and ``var`` compute them."""
    mean = total / max(count, 1.0)
    if count < 2:
        return mean, np.ones_like(total)
    return mean, np.maximum(sumsq / count - mean * mean, 0.0)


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
