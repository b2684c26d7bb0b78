"""Connecting to Ray (``--backend ray``): the one place that imports it.

Nothing else in optexp imports Ray at module level, so it is needed only when a run or a grid
asks for it. :func:`init_ray` attaches to a running cluster (``--ray-address``, e.g. one
started with ``ray start --head``), or starts a local Ray on this machine; a Ray already
initialized in this process (by the user, or a test fixture) is used as it is.
"""

from __future__ import annotations

import os
from typing import Any

from optexp.errors import ConfigError

RAY_MISSING = "--backend ray needs Ray, which is not installed: pip install 'optexp[ray]'"


def import_ray() -> Any:
    """The ``ray`` module, or a one-line :class:`ConfigError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise ConfigError(RAY_MISSING) from None
    return ray


def init_ray(address: str = "", *, min_cpus: int = 1) -> Any:
    """``ray`` initialized: connected to ``address`` or, when it is empty, a local Ray with
    ``max(os.cpu_count(), min_cpus)`` logical CPUs (no dashboard). Raises :class:`ConfigError`
    if the cluster has fewer than ``min_cpus`` CPUs (actors that cannot be placed would wait
    forever)."""
    ray = import_ray()
    if not ray.is_initialized():
        if address:
            try:
                ray.init(address=address, log_to_driver=True)
            except ConnectionError as e:
                first = str(e).splitlines()[0] if str(e) else ""
                raise ConfigError(
                    f"cannot connect to the Ray cluster at --ray-address {address!r}: {first}"
                ) from None
        else:
            ray.init(
                num_cpus=max(os.cpu_count() or 1, min_cpus),
                include_dashboard=False,
                log_to_driver=True,
            )
    have = int(ray.cluster_resources().get("CPU", 0))
    if have < min_cpus:
        raise ConfigError(
            f"the Ray cluster has {have} CPUs, fewer than the {min_cpus} the workers need (one "
            "each): lower --workers or add nodes"
        )
    return ray
