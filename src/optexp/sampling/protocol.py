"""The sampler protocol the policy-gradient loop reads (sec. 3.5): one iteration's data per call.

:class:`SampleSource` is what :class:`~optexp.algos.policy_gradient.PolicyGradientAlgorithm`
holds as ``source``: :class:`~optexp.sampling.gae.SinglePathGAE` (single path, sec.
3.5.1, with GAE advantages, Eq. 26) and :class:`~optexp.sampling.vine.VineSampler` (sec. 3.5.2)
both satisfy it. (The lower-level :class:`~optexp.sampling.single_path.SinglePathSampler`,
``collect(policy, n_steps) -> Batch``, is not a source: it returns raw time-major steps, and
``SinglePathGAE`` turns them into an update batch.)
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

from optexp.options import Real, option

if TYPE_CHECKING:
    from torch import nn

    from optexp.core.normalization import Normalizer
    from optexp.data import Batch, Sample
    from optexp.envs.base import VecEnv


@runtime_checkable
class SampleSource(Protocol):
    """Yields one iteration's :class:`~optexp.data.Sample` for a policy.

    ``collect(policy)`` simulates π (and the branches, for vine) and returns the update batch
    (``obs [B, *obs_shape]``, ``actions [B, ...]``, ``scores [B]``), the environment steps it
    cost, the episodes that ended and, where a value function is fitted, its regression data.
    ``get_state``/``set_state`` save and restore everything the next ``collect`` depends on
    (environments, random generators, episode accumulators, the normalizer), so a resumed run
    samples bit for bit what the uninterrupted run would have.
    """

    @property
    def normalizer(self) -> Normalizer:
        """The observation normalizer the source updates (checkpoints store its state)."""
        ...

    def collect(self, policy: nn.Module) -> Sample: ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


class StepSampler(Protocol):
    """The raw single-path simulator under :class:`~optexp.sampling.gae.SinglePathGAE`:
    :class:`~optexp.sampling.single_path.SinglePathSampler` (this process) or
    :class:`~optexp.sampling.ray_sampler.RaySampler` (Ray actors)."""

    @property
    def env(self) -> VecEnv:
        """The vector environment (for a Ray sampler the driver's copy: its spaces and
        ``num_envs``)."""
        ...

    @property
    def normalizer(self) -> Normalizer: ...

    def collect(self, policy: nn.Module, n_steps: int) -> Batch: ...

    @property
    def return_scale(self) -> float | None:
        """The running std of the discounted return in the units of the rewards handed to
        learning (:mod:`optexp.sampling.return_scale`); None when not tracked or not known."""
        ...

    def get_state(self) -> dict[str, Any]: ...

    def set_state(self, state: dict[str, Any]) -> None: ...


def check_source(source: object) -> SampleSource:
    """``source`` if it is a :class:`SampleSource`, else a one-line ``TypeError`` saying which
    member is missing or has the wrong signature (``isinstance`` alone checks only names)."""
    name = type(source).__name__
    for member in ("normalizer", "collect", "get_state", "set_state"):
        if not hasattr(source, member):
            raise TypeError(f"{name} is not a SampleSource: it has no {member!r}")
    params = [
        p
        for p in inspect.signature(source.collect).parameters.values()  # type: ignore[attr-defined]
        if p.default is inspect.Parameter.empty
        and p.kind not in (inspect.Parameter.VAR_POSITIONAL, inspect.Parameter.VAR_KEYWORD)
    ]
    if len(params) != 1:
        got = ", ".join(p.name for p in params) or "nothing"
        raise TypeError(
            f"{name}.collect must take exactly the policy (collect(policy) -> Sample), it "
            f"requires {got}; wrap a SinglePathSampler in SinglePathGAE"
        )
    assert isinstance(source, SampleSource)
    return source


@dataclass(kw_only=True)
class DiscountOptions:
    """The discount every sampler reads (a shared key)."""

    gamma: float = option("discount γ", check=Real(lo=0.0, hi=1.0), shared=True, default=0.99)
