"""The data types that flow between the layers (a leaf module: it imports nothing of optexp).

* :class:`Batch` — the time-major rollout a sampler collects (``[T, N, ...]``).
* :class:`FrameStacks` — stacked frames stored once: ``[..., S, H, W]`` observations as unique
  ``[F, H, W]`` uint8 frames plus ``[..., S]`` indices, gathered chunk by chunk by the networks.
* :class:`UpdateBatch` — the flat batch a policy update reads (``[B, ...]``); advantage
  estimation turns a :class:`Batch` into one, and the vine sampler produces one directly, so
  every policy update reads one type.
* :class:`EpisodeStats` — the episodes that ended in one iteration.
* :class:`Sample` — one iteration's data from any sample source: the update batch, the steps it
  cost, its episodes and the value-function regression data.
* :func:`stat`, :func:`columns_of` — statistics records (:class:`EpisodeStats`, the step rules'
  and the value fit's) declare their progress.csv columns: each field, made with :func:`stat`,
  is one column with a one-line description and, if the console shows it, a header and format.

Observations keep the dtype the environment gives (uint8 frames stay uint8 until the network).
:data:`Obs` is either a tensor or :class:`FrameStacks`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import MISSING, dataclass, field
from typing import Any, Literal, TypeAlias, overload

import numpy as np
import torch
from torch import Tensor

_DOC = "optexp.column"
_CONSOLE = "optexp.console"


@dataclass(frozen=True, kw_only=True)
class Column:
    """One progress.csv column, declared by a field of a statistics record (see :func:`stat`).

    Attributes:
        name: the column's name (the field's).
        doc: one line: what the figure is.
        console: ``(header, format)`` where the console table shows the column (the format is
            for a float, e.g. ``"{:>7.4f}"``); None where it does not.
    """

    name: str
    doc: str
    console: tuple[str, str] | None = None


def stat(doc: str, *, default: Any = MISSING, console: tuple[str, str] | None = None) -> Any:
    """A field of a statistics record: one progress.csv column described by ``doc`` (and shown
    in the console table as ``console = (header, format)``)."""
    if not doc.strip():
        raise ValueError("a statistics column needs a one-line description")
    return field(default=default, metadata={_DOC: doc, _CONSOLE: console})


def columns_of(*records: type) -> tuple[Column, ...]:
    """The progress.csv columns that statistics record types declare, in their field order.

    Raises:
        TypeError: a type is not a dataclass, or one of its fields was not made with
            :func:`stat` (every field of a statistics record is a column and says what it is).
        ValueError: two records declare the same column.
    """
    out: list[Column] = []
    owner: dict[str, str] = {}
    for rec in records:
        if not (isinstance(rec, type) and dataclasses.is_dataclass(rec)):
            raise TypeError(f"{rec!r} is not a statistics record (a dataclass type)")
        for f in dataclasses.fields(rec):
            if _DOC not in f.metadata:
                raise TypeError(
                    f"{rec.__qualname__}.{f.name} is not a column: declare it with "
                    "optexp.data.stat('what it is')"
                )
            if f.name in owner:
                raise ValueError(
                    f"column {f.name!r} is declared by both {owner[f.name]} and {rec.__qualname__}"
                )
            owner[f.name] = rec.__qualname__
            out.append(Column(name=f.name, doc=f.metadata[_DOC], console=f.metadata[_CONSOLE]))
    return tuple(out)


class FrameStacks:
    """Observations that are stacks of frames, each frame stored once (Atari, sec. 3.8.2).

    Consecutive observations of one environment share ``S − 1`` frames: a step adds one new
    frame, not a new stack. ``frames [F, H, W]`` holds each distinct frame once and ``index
    [..., S]`` (int64) says which frames, oldest first, make each observation; the observations
    are ``frames[index]``, of shape ``[..., S, H, W]``. Indexing the leading dimensions
    (``x[idx]``, ``x.reshape(-1, S, H, W)``) selects indices and copies no frames; a network
    gathers real tensors with :meth:`tensor`, a chunk at a time (:class:`optexp.models.cnn.
    ConvTorso`). Several ``FrameStacks`` (a batch's ``obs`` and ``next_obs``) may share one
    ``frames`` tensor.

    Args:
        frames: ``[F, H, W]`` the distinct frames (any dtype; uint8 for Atari).
        index: ``[..., S]`` int64 indices into ``frames``.
    """

    def __init__(self, *, frames: Tensor, index: Tensor) -> None:
        if frames.dim() != 3:
            raise ValueError(f"frames must be [F, H, W], got shape {tuple(frames.shape)}")
        if index.dtype != torch.int64 or index.dim() < 1:
            raise ValueError(
                f"index must be an int64 tensor [..., S], got {index.dtype} {tuple(index.shape)}"
            )
        self.frames = frames
        self.index = index

    @property
    def shape(self) -> torch.Size:
        """``[..., S, H, W]``, the shape of :meth:`tensor`."""
        return torch.Size((*self.index.shape, *self.frames.shape[1:]))

    @property
    def dtype(self) -> torch.dtype:
        return self.frames.dtype

    def __len__(self) -> int:
        return int(self.index.shape[0])

    def dim(self) -> int:
        return self.index.dim() + 2

    def __getitem__(self, key: Any) -> FrameStacks:
        """Select along the leading dimensions (slices, index tensors, boolean masks); the
        stack and frame dimensions are kept whole."""
        if isinstance(key, int):
            raise TypeError("FrameStacks[int] is a single stack: index with a slice or a tensor")
        index = self.index[key]
        if index.dim() < 1 or index.shape[-1] != self.index.shape[-1]:
            raise IndexError(
                f"FrameStacks indexes only its leading dimensions {tuple(self.index.shape[:-1])}"
            )
        return FrameStacks(frames=self.frames, index=index)

    def reshape(self, *shape: int) -> FrameStacks:
        """A new shape of the leading dimensions; the last three (S, H, W) must stay."""
        if len(shape) == 1 and isinstance(shape[0], tuple | list | torch.Size):
            shape = tuple(shape[0])
        tail = tuple(self.shape[-3:])
        if len(shape) < 3 or tuple(shape[-3:]) != tail:
            raise ValueError(
                f"FrameStacks.reshape keeps the stack and frame dimensions {tail}, got {shape}"
            )
        return FrameStacks(frames=self.frames, index=self.index.reshape(*shape[:-3], tail[0]))

    def tensor(self) -> Tensor:
        """The observations as one tensor ``[..., S, H, W]`` (copies the frames)."""
        flat = self.index.reshape(-1)
        return self.frames.index_select(0, flat).view(self.shape)

    @property
    def nbytes(self) -> int:
        """Bytes of the frames and the index (frames shared with another object count here
        too; :meth:`Batch.nbytes` counts shared storage once)."""
        return _nbytes(self.frames) + _nbytes(self.index)


Obs: TypeAlias = Tensor | FrameStacks


def as_tensor(x: Obs) -> Tensor:
    """The observations as a tensor (:meth:`FrameStacks.tensor` gathers the frames)."""
    return x.tensor() if isinstance(x, FrameStacks) else x


def _nbytes(t: Tensor) -> int:
    return t.untyped_storage().nbytes()


@dataclass
class Batch:
    """A time-major batch of ``T`` steps from ``N`` environments.

    Attributes:
        obs: ``[T, N, *obs_shape]`` the (normalized) observations the policy acted on: float32,
            or the environment's own dtype (uint8 frames) when no normalizer applies; stacked
            frames may come as :class:`FrameStacks` (each frame stored once).
        next_obs: ``[T, N, *obs_shape]`` (dtype and type as ``obs``) the state each step
            reached, before any reset: the bootstrap state at a truncation.
        actions: ``[T, N, act_dim]`` float32 (continuous), ``[T, N]`` or ``[T, N, k]`` int64.
        log_probs: ``[T, N]`` log π_old(a_t|s_t) at sampling time.
        rewards: ``[T, N]`` float32, the environment's raw rewards.
        terminated: ``[T, N]`` bool, true terminal state reached.
        truncated: ``[T, N]`` bool, time limit reached.
        timesteps: ``[T, N]`` int64, the step index within its episode.
        episode_returns: undiscounted returns of the episodes that ended in this batch.
        episode_lengths: their lengths.
    """

    obs: Obs
    next_obs: Obs
    actions: Tensor
    log_probs: Tensor
    rewards: Tensor
    terminated: Tensor
    truncated: Tensor
    timesteps: Tensor
    episode_returns: list[float] = field(default_factory=list)
    episode_lengths: list[int] = field(default_factory=list)

    @property
    def num_steps(self) -> int:
        """T × N, the number of environment steps in the batch."""
        return int(self.rewards.numel())

    @overload
    def flat(self, x: Tensor) -> Tensor: ...
    @overload
    def flat(self, x: FrameStacks) -> FrameStacks: ...
    @overload
    def flat(self, x: Obs) -> Obs: ...
    def flat(self, x: Obs) -> Obs:
        """``[T, N, ...] -> [T·N, ...]``."""
        return x.reshape(-1, *x.shape[2:])

    @property
    def nbytes(self) -> int:
        """Bytes the batch holds in tensors, each storage counted once (``obs`` and
        ``next_obs`` share their frames or, without frame storage, are two copies)."""
        seen: dict[int, int] = {}
        for f in dataclasses.fields(self):
            x = getattr(self, f.name)
            for t in (x.frames, x.index) if isinstance(x, FrameStacks) else (x,):
                if isinstance(t, Tensor):
                    st = t.untyped_storage()
                    seen[st.data_ptr()] = st.nbytes()
        return sum(seen.values())


Estimator = Literal["importance", "self_normalized", "exact_sum"]
ESTIMATORS: tuple[str, ...] = ("importance", "self_normalized", "exact_sum")


@dataclass(frozen=True, kw_only=True)
class UpdateBatch:
    """The one flat batch a policy update reads, from any sampler (single path or vine).

    Attributes:
        obs: ``[B, *obs_shape]`` the states s_n the policy acted on (normalized; a tensor or
            :class:`FrameStacks`).
        actions: ``[B, *act_shape]`` the actions a_n.
        scores: ``[B]`` Â_n (``importance``: single path with GAE, Eq. 35) or Q̂(s_n, a_n)
            (``self_normalized`` / ``exact_sum``: vine, sec. 3.5.2).
        weights: ``[B]`` per-sample weights of the importance estimator (None: all 1).
        behavior_log_prob: ``[B]`` log q(a_n|s_n) of the distribution the actions were drawn
            from, when it is not π_old (the vine's uniform q on discrete actions; None: q = π_old).
        group_size: for the vine estimators, the K consecutive samples that share one state
            of the rollout set (samples are ordered state-major: ``[N_states · K]``).
        estimator: how L(θ) is formed from the samples:
            ``importance`` — (1/B) Σ w_n π_θ(a_n|s_n)/π_old(a_n|s_n) Â_n (Eq. 35);
            ``self_normalized`` — per state Σ_k r_k Q̂_k / Σ_k r_k, r_k = π_θ/π_old (sec. 3.5.2);
            ``exact_sum`` — per state Σ_k π_θ(a_k|s) Q̂_k over all K actions (sec. 3.5.2).
        score_scale: the running standard deviation of the discounted return, in the units of
            ``scores`` (None: unknown); TRPO's step compares the scores' spread with it.
    """

    obs: Obs
    actions: Tensor
    scores: Tensor
    weights: Tensor | None = None
    behavior_log_prob: Tensor | None = None
    group_size: int = 1
    estimator: Estimator = "importance"
    score_scale: float | None = None

    def __post_init__(self) -> None:
        B = self.obs.shape[0]
        if self.actions.shape[0] != B or self.scores.shape != (B,):
            raise ValueError(
                f"UpdateBatch shapes disagree: obs {tuple(self.obs.shape)}, actions "
                f"{tuple(self.actions.shape)}, scores {tuple(self.scores.shape)} (need [B])"
            )
        if self.weights is not None and self.weights.shape != (B,):
            raise ValueError(f"weights must be [B] = [{B}], got {tuple(self.weights.shape)}")
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator {self.estimator!r} unknown: use one of {ESTIMATORS}")
        if self.estimator != "importance" and (self.group_size < 1 or B % self.group_size):
            raise ValueError(f"group_size {self.group_size} does not divide the batch size {B}")

    @property
    def size(self) -> int:
        return int(self.obs.shape[0])


@dataclass(frozen=True, kw_only=True)
class EpisodeStats:
    """Undiscounted, raw-reward statistics of the episodes that ended in one iteration."""

    return_mean: float = stat(
        "mean undiscounted return of the episodes that ended in this iteration",
        default=math.nan,
        console=("return", "{:>8.1f}"),
    )
    return_std: float = stat("standard deviation of those returns", default=math.nan)
    episode_length_mean: float = stat(
        "mean length of those episodes", default=math.nan, console=("len", "{:>6.0f}")
    )
    episodes: float = stat("episodes that ended in this iteration", default=0.0)

    @classmethod
    def of(cls, returns: list[float], lengths: list[int]) -> EpisodeStats:
        if not returns:
            return cls()
        return cls(
            return_mean=float(np.mean(returns)),
            return_std=float(np.std(returns)),
            episode_length_mean=float(np.mean(lengths)),
            episodes=float(len(returns)),
        )


@dataclass
class Sample:
    """One iteration's data, from any sample source.

    Attributes:
        batch: what the policy update reads.
        env_steps: simulator steps this cost.
        episodes: statistics of the episodes that ended.
        value_obs, value_targets: ``[B, ...]``, ``[B]`` regression data for V (None: no V).
    """

    batch: UpdateBatch
    env_steps: int
    episodes: EpisodeStats
    value_obs: Obs | None = None
    value_targets: Tensor | None = None
