"""Finite-value guards: a NaN or infinity stops training with one line, before it is saved.

The batch check runs in the trainer on the collected batch (``[T, N]``: the sub-environment is
the ``N`` index); the parameter check after each update. Neither writes anything, so the run's
newest checkpoint stays the last good one.
"""

from __future__ import annotations

import torch
from torch import nn

from optexp.data import Batch
from optexp.errors import NonFiniteError


def _first_bad(x: torch.Tensor) -> tuple[int, list[int]] | None:
    """``x [T, N, ...]``: the first step ``t`` with a non-finite entry and the envs bad there."""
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
    if len(envs) == n and n > 1:
        where = (
            f"every sub-environment (0-{n - 1}; a running normalizer spreads one environment's "
            "non-finite value to all of them)"
        )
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
