"""A trained policy for your own code: ``agent = optexp.load(run_dir)``.

``agent.predict(obs)`` applies the run's (frozen) observation normalizer, the policy and the
action-space bounds, for one observation ``[*obs_shape]`` or a batch ``[B, *obs_shape]``.
``agent.export(path)`` writes the deterministic acting network, normalizer included, as a
``torch.export`` program (``.pt2``) that gives the same actions as ``predict``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from torch import Tensor, nn

from optexp.config import ConfigError, TrainConfig
from optexp.core.normalization import Normalizer, RunningNormalizer
from optexp.errors import NonFiniteError
from optexp.run import run_dir as rd
from optexp.run.checkpoint import CheckpointError, Loaded, load_latest


class ActingNetwork(nn.Module):
    """``obs [B, *obs_shape] -> action``: normalizer, policy, mode, clipping to the action bounds.

    Computes the normalizer in float64 exactly as
    :class:`~optexp.core.normalization.RunningNormalizer` does, so the actions equal
    :meth:`Agent.predict`'s bit for bit.
    """

    # buffers registered in __init__ (declared so that they type as tensors, not modules)
    obs_mean: Tensor
    obs_inv_std: Tensor
    low: Tensor
    high: Tensor

    def __init__(
        self,
        *,
        policy: nn.Module,
        normalizer: Normalizer,
        action_space: gym.Space,
    ) -> None:
        super().__init__()
        self.policy = policy
        self.normalize = isinstance(normalizer, RunningNormalizer)
        if isinstance(normalizer, RunningNormalizer):
            mean, inv_std = normalizer.stats()  # the acting statistics
            self.register_buffer("obs_mean", torch.from_numpy(np.asarray(mean, np.float64)))
            self.register_buffer("obs_inv_std", torch.from_numpy(np.asarray(inv_std, np.float64)))
            self.clip = float(normalizer.clip)
        else:
            self.clip = 0.0
        self.continuous = isinstance(action_space, gym.spaces.Box)
        if self.continuous:
            assert isinstance(action_space, gym.spaces.Box)
            self.register_buffer("low", torch.as_tensor(action_space.low, dtype=torch.float32))
            self.register_buffer("high", torch.as_tensor(action_space.high, dtype=torch.float32))

    def normalized(self, obs: Tensor) -> Tensor:
        """``[B, *obs_shape]`` -> normalized float32 ``[B, *obs_shape]``."""
        if not self.normalize:
            return obs.to(torch.float32)
        z = (obs.to(torch.float64) - self.obs_mean) * self.obs_inv_std
        return z.clamp(-self.clip, self.clip).to(torch.float32)

    def bound(self, action: Tensor) -> Tensor:
        if self.continuous:
            return torch.minimum(torch.maximum(action, self.low), self.high)
        return action

    def forward(self, obs: Tensor) -> Tensor:
        """The deterministic action (mean, or most likely category) for ``obs [B, *obs_shape]``."""
        return self.bound(self.policy(self.normalized(obs)).mode())


class Agent:
    """A trained policy loaded from a run folder (use :func:`load`)."""

    def __init__(
        self,
        *,
        config: TrainConfig,
        net: ActingNetwork,
        observation_space: gym.Space,
        action_space: gym.Space,
        iterations: int,
        seed: int = 0,
    ) -> None:
        self.config = config
        self.net = net.eval()
        self.observation_space = observation_space
        self.action_space = action_space
        self.iterations = iterations
        if observation_space.shape is None:
            raise ValueError(f"observation space {observation_space} has no shape: use a Box")
        self.obs_shape = tuple(int(d) for d in observation_space.shape)
        self.obs_dim = int(np.prod(self.obs_shape))
        self.generator = torch.Generator().manual_seed(seed)

    def predict(self, obs: Any, deterministic: bool = True) -> np.ndarray:
        """The action for one observation ``[*obs_shape]`` or a batch ``[B, *obs_shape]``.

        Returns ``[act_dim]`` / ``[B, act_dim]`` float32 (Box, clipped to its bounds), or an int64
        scalar / ``[B]`` (Discrete), ``[k]`` / ``[B, k]`` (MultiDiscrete). ``deterministic=False``
        samples from the stochastic policy (seeded by ``load(..., seed=)``).
        """
        x = np.asarray(obs)
        k = len(self.obs_shape)
        single = x.shape == self.obs_shape
        if not single and (x.ndim != k + 1 or tuple(x.shape[1:]) != self.obs_shape):
            shape = ", ".join(map(str, self.obs_shape))
            raise ValueError(f"obs must have shape [{shape}] or [B, {shape}], got {list(x.shape)}")
        if not np.issubdtype(x.dtype, np.number):
            raise ValueError(f"obs must be numeric, got dtype {x.dtype}")
        if not np.isfinite(x).all():
            bad = np.argwhere(~np.isfinite(x))[0].tolist()
            raise NonFiniteError(
                f"obs holds a non-finite value ({x[tuple(bad)]} at index {bad}): the policy "
                "has no meaningful action for it"
            )
        if x.ndim == k + 1 and x.shape[0] == 0:  # an empty batch: an empty batch of actions
            one = self.predict(np.zeros(self.obs_shape, np.float32))  # (draws no sample)
            return np.empty((0, *np.shape(one)), dtype=np.asarray(one).dtype)
        t = torch.from_numpy(np.ascontiguousarray(x[None] if single else x))
        with torch.inference_mode():
            if deterministic:
                a = self.net(t)
            else:
                a = self.net.bound(self.net.policy(self.net.normalized(t)).sample(self.generator))
        out = a.numpy()
        return out[0] if single else out

    def export(self, path: str | Path) -> Path:
        """Write the deterministic acting network (normalizer and bounds included) as a
        ``torch.export`` program; load it with ``torch.export.load(path).module()``."""
        path = Path(path)
        example = torch.zeros(2, *self.obs_shape, dtype=torch.float32)
        batch = torch.export.Dim("batch", min=1)
        program = torch.export.export(self.net, (example,), dynamic_shapes=({0: batch},))
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.export.save(program, str(path))
        return path


def load_run(run_dir: str | Path, action: str) -> tuple[TrainConfig, Loaded]:
    """A run folder's config and newest good checkpoint (one-line errors)."""
    from optexp.config import config_from_dict
    from optexp.run.resume import check_consistent

    path = Path(run_dir)
    rd.check_run_dir(path, action)
    saved = rd.read_config_json(path)
    config_from_dict(saved, repr(str(path / rd.CONFIG)))
    loaded = load_latest(path)
    if loaded is None:
        raise CheckpointError(f"cannot {action} {str(path)!r}: the run has no checkpoint yet")
    return check_consistent(path, saved, loaded), loaded


def load(run_dir: str | Path, seed: int = 0) -> Agent:
    """The trained policy of a run folder (its newest good checkpoint)."""
    from optexp.envs.make import make_env
    from optexp.models.actor import actor_from_config

    cfg, loaded = load_run(run_dir, "load")
    probe = make_env(cfg.env, 1, seed=cfg.seed, **cfg.env_kwargs)
    try:
        policy, norm = actor_from_config(cfg, probe)
        obs_space, act_space = probe.single_observation_space, probe.single_action_space
    finally:
        probe.close()
    comp = loaded.state["components"]
    try:
        policy.load_state_dict(comp["policy"])
        norm.load_state_dict(comp["sampler"]["normalizer"])
    except (KeyError, RuntimeError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise ConfigError(
            f"checkpoint {loaded.path.name} does not match the run's config: {first}"
        ) from None
    net = ActingNetwork(policy=policy, normalizer=norm, action_space=act_space)
    return Agent(
        config=cfg,
        net=net,
        observation_space=obs_space,
        action_space=act_space,
        iterations=int(loaded.state["next_iter"]),
        seed=seed,
    )
