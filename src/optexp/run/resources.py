"""Resource checks before a run allocates anything: networks that cannot fit in memory.

``--policy-hidden 65536 65536`` passes the per-field check (each width is at most 65,536) but
is a 4.3e9-parameter network: 17 GB as float32, before gradients, conjugate-gradient vectors
and optimizer moments. Refusing it here, from the widths and the environment's spaces, gives one
line instead of an allocator failure (or the kernel's OOM killer) halfway through building.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from typing import Any

import gymnasium as gym

from optexp.errors import ConfigError

# float32 copies of the parameters a training step holds at once: the parameters, their
# gradient, the CG vectors (x, r, p, Fisher-vector product), the step and two Adam moments
TRAINING_COPIES = 8


def mlp_parameters(sizes: Sequence[int]) -> int:
    """Weights and biases of a fully connected network with layer widths ``sizes``."""
    return sum(a * b + b for a, b in itertools.pairwise(sizes))


def _flat(space: gym.Space) -> int:
    if isinstance(space, gym.spaces.Discrete):
        return int(space.n)
    if isinstance(space, gym.spaces.MultiDiscrete):
        return int(sum(space.nvec.ravel()))
    return int(math.prod(space.shape or (1,)))


def available_memory() -> int | None:
    """Bytes of memory available now (``MemAvailable``), or ``None`` where unknown."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def check_network_memory(cfg: Any, env: Any, available: int | None = None) -> None:
    """Refuse networks whose training state cannot fit in the memory available.

    Args:
        cfg: the run's config (``policy_hidden``, ``vf_hidden``).
        env: the vector env (its single observation and action spaces give the input and
            output widths).
        available: bytes available (default: :func:`available_memory`).
    """
    if available is None:
        available = available_memory()
    if available is None:
        return
    obs, act = _flat(env.single_observation_space), _flat(env.single_action_space)
    nets = {
        "policy_hidden": mlp_parameters([obs, *cfg.policy_hidden, 2 * act]),
        "vf_hidden": mlp_parameters([obs + 1, *cfg.vf_hidden, 1]),
    }
    need = 4 * TRAINING_COPIES * sum(nets.values())
    if need > available:
        name = max(nets, key=lambda k: nets[k])
        widths = " ".join(map(str, getattr(cfg, name))) or "(none)"
        raise ConfigError(
            f"--{name.replace('_', '-')} {widths} makes a network of {nets[name]:.3g} parameters "
            f"({4 * nets[name] / 1e9:.3g} GB as float32, about {need / 1e9:.3g} GB to train); "
            f"{available / 1e9:.3g} GB of memory is available: use smaller layers"
        )
