"""Finite-value guards: a NaN or infinity stops training with one line, before it is saved.

The batch check runs at the single-path sampler's boundary on the collected batch (``[T, N]``:
the sub-environment is the ``N`` index); the step check on each step of the other samplers'
loops (vine, population evaluation: :func:`optexp.sampling.rollout.run_episodes`); the
parameter check after each update. None writes anything, so the run's newest checkpoint stays
the last good one.
"""

from __future__ import annotations

from typing import NoReturn

import numpy as np
import torch
from torch import nn

from optexp.data import Batch, FrameStacks, Obs, as_tensor
from optexp.errors import NonFiniteError


def _first_bad(x: Obs) -> tuple[int, list[int]] | None:
    """``x [T, N, ...]``: the first step ``t`` with a non-finite entry and the envs bad there."""
    if isinstance(x, FrameStacks):
        if not x.dtype.is_floating_point or bool(torch.isfinite(x.frames).all()):
            return None  # integer frames (Atari's uint8) are always finite
        x = as_tensor(x)
    bad = ~torch.isfinite(x.reshape(x.shape[0], x.shape[1], -1)).all(-1)  # [T, N]
    rows = torch.nonzero(bad.any(1)).flatten()
    if rows.numel() == 0:
        return None
    t = int(rows[0])
    return t, torch.nonzero(bad[t]).flatten().tolist()


def check_batch_finite(batch: Batch) -> None:
    """Raise :class:`NonFiniteError` naming the step and sub-environment of the first NaN/inf
    in the batch's rewards or observations."""
    n = batch.rewards.shape[1]
    found = []
    for what, x in (("reward", batch.rewards), ("observation", batch.next_obs)):
        hit = _first_bad(x)
        if hit is not None:
            found.append((hit[0], what, hit[1]))
    if not found:
        return
    t, what, envs = min(found)
    _raise(t, what, envs, n, normalized=True)


def check_step_finite(t: int, rewards: np.ndarray, obs: np.ndarray) -> None:
    """Raise :class:`NonFiniteError` naming step ``t`` and the sub-environments if the step's
    rewards ``[N]`` or reached observations ``[N, ...]`` hold a NaN or infinity."""
    n = rewards.shape[0]
    if np.isfinite(rewards).all() and np.isfinite(obs).all():
        return  # the common case: one pass over each array
    for what, x in (("reward", rewards), ("observation", obs.reshape(n, -1))):
        bad = ~np.isfinite(x.reshape(n, -1)).all(-1)
        if bad.any():
            _raise(t, what, np.flatnonzero(bad).tolist(), n, normalized=False)


def _raise(t: int, what: str, envs: list[int], n: int, *, normalized: bool) -> NoReturn:
    if len(envs) == n and n > 1:
        where = f"every sub-environment (0-{n - 1}"
        if normalized:
            where += (
                "; a running normalizer spreads one environment's non-finite value to all of them"
            )
        where += ")"
    else:
        where = "sub-environment " + ", ".join(str(i) for i in envs)
    raise NonFiniteError(f"the environment returned a non-finite {what} at step {t} in {where}")


def check_params_finite(modules: dict[str, nn.Module]) -> None:
    """Raise :class:`NonFiniteError` if any parameter of the named modules is NaN or infinite."""
    for name, m in modules.items():
        for pname, p in m.named_parameters():
            if not torch.isfinite(p).all():
                raise NonFiniteError(
                    f"the {name} update produced non-finite parameters ({pname}): a NaN or "
                    "infinite loss or gradient"
                )
