"""Action distributions with analytic KL and Fisher metric (thesis sec. 3.12.1, 3.13).

Each distribution is a thin value type over its *distribution parameters* μ (the thesis's
"mean parameter vector"): the network maps a state to μ, and everything the policy optimizer
needs — log-probability, entropy, KL between two μ's, and the Fisher metric
``M = kl''(μ, μ_old)`` — is a closed-form function of μ.

Shapes: a batch of ``B`` states gives parameters with a leading ``[B]`` dimension; ``log_prob``,
``entropy`` and ``kl`` return ``[B]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

LOG_2PI = math.log(2.0 * math.pi)


@dataclass(frozen=True)
class DiagGaussian:
    """Diagonal Gaussian N(mean, diag(exp(log_std))²) (sec. 3.13: μ = [mean, stdev]).

    Attributes:
        mean: ``[B, d]`` means.
        log_std: ``[B, d]`` or ``[d]`` log standard deviations (state-independent in the thesis).
    """

    mean: Tensor
    log_std: Tensor

    @property
    def params(self) -> tuple[Tensor, Tensor]:
        """The distribution parameters μ = (mean ``[B, d]``, log_std broadcast to ``[B, d]``)."""
        return self.mean, self.log_std.expand_as(self.mean)

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        """Draw one action per state, ``[B, d]``."""
        noise = torch.randn(
            self.mean.shape, generator=generator, dtype=self.mean.dtype, device=self.mean.device
        )
        return self.mean + noise * self.log_std.exp()

    def mode(self) -> Tensor:
        """The mean action, ``[B, d]`` (the deterministic policy used in evaluation)."""
        return self.mean

    def log_prob(self, actions: Tensor) -> Tensor:
        """log N(a; mean, σ²) summed over action dimensions, ``[B]``."""
        z = (actions - self.mean) * torch.exp(-self.log_std)
        return (-0.5 * z.pow(2) - self.log_std - 0.5 * LOG_2PI).sum(-1)

    def entropy(self) -> Tensor:
        """Differential entropy, ``[B]``."""
        _, log_std = self.params
        return (log_std + 0.5 * (LOG_2PI + 1.0)).sum(-1)

    def kl(self, other: DiagGaussian) -> Tensor:
        """KL(self ‖ other) in closed form, ``[B]``."""
        m0, s0 = self.params
        m1, s1 = other.params
        var_ratio = torch.exp(2.0 * (s0 - s1))
        return (s1 - s0 + 0.5 * (var_ratio + (m0 - m1).pow(2) * torch.exp(-2.0 * s1) - 1.0)).sum(-1)

    def fisher_product(self, tangent: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        """M·v for a tangent v in μ-space, where M = ∂²/∂μ² kl(μ_self ‖ μ) at μ = μ_self.

        For (mean, log_std): M is diagonal with 1/σ² on the means and 2 on the log stds
        (Eq. 21's kl''_ab for the Gaussian).
        """
        dm, ds = tangent
        _, log_std = self.params
        return dm * torch.exp(-2.0 * log_std), 2.0 * ds

    def detach(self) -> DiagGaussian:
        """A snapshot: ``log_std`` is usually the policy's parameter itself, so it is copied
        (a detached view would follow the parameter when a step rule moves it in place)."""
        return DiagGaussian(self.mean.detach(), self.log_std.detach().clone())


@dataclass(frozen=True)
class Categorical:
    """Categorical distribution over ``K`` choices, parameterized by logits ``[B, K]``."""

    logits: Tensor

    @property
    def params(self) -> tuple[Tensor]:
        return (self.logits,)

    @property
    def log_probs_all(self) -> Tensor:
        """Normalized log-probabilities, ``[B, K]``."""
        return torch.log_softmax(self.logits, dim=-1)

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        """Draw one choice per state, ``[B]`` (int64)."""
        probs = torch.softmax(self.logits, dim=-1)
        return torch.multinomial(probs, 1, generator=generator).squeeze(-1)

    def mode(self) -> Tensor:
        return self.logits.argmax(-1)

    def log_prob(self, actions: Tensor) -> Tensor:
        return self.log_probs_all.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)

    def entropy(self) -> Tensor:
        logp = self.log_probs_all
        return -(logp.exp() * logp).sum(-1)

    def kl(self, other: Categorical) -> Tensor:
        logp = self.log_probs_all
        return (logp.exp() * (logp - other.log_probs_all)).sum(-1)

    def fisher_product(self, tangent: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        """M·v with M = diag(p) − ppᵀ, the Hessian of kl(p ‖ softmax(logits)) in the logits."""
        (dz,) = tangent
        p = torch.softmax(self.logits, dim=-1)
        return (p * dz - p * (p * dz).sum(-1, keepdim=True),)

    def detach(self) -> Categorical:
        return Categorical(self.logits.detach())


@dataclass(frozen=True)
class FactoredCategorical:
    """Independent categoricals over action factors (sec. 3.13, e.g. Atari's 3 + 3 + 2).

    Attributes:
        logits: ``[B, sum(sizes)]`` concatenated logits.
        sizes: the number of choices of each factor.
    """

    logits: Tensor
    sizes: tuple[int, ...]

    @property
    def params(self) -> tuple[Tensor]:
        return (self.logits,)

    def factors(self) -> list[Categorical]:
        return [Categorical(z) for z in torch.split(self.logits, list(self.sizes), dim=-1)]

    def sample(self, generator: torch.Generator | None = None) -> Tensor:
        """``[B, n_factors]`` int64."""
        return torch.stack([f.sample(generator) for f in self.factors()], dim=-1)

    def mode(self) -> Tensor:
        return torch.stack([f.mode() for f in self.factors()], dim=-1)

    def log_prob(self, actions: Tensor) -> Tensor:
        return sum(
            (f.log_prob(actions[..., i]) for i, f in enumerate(self.factors())),
            start=torch.zeros((), dtype=self.logits.dtype),
        )

    def entropy(self) -> Tensor:
        return torch.stack([f.entropy() for f in self.factors()], -1).sum(-1)

    def kl(self, other: FactoredCategorical) -> Tensor:
        pairs = zip(self.factors(), other.factors(), strict=True)
        return torch.stack([a.kl(b) for a, b in pairs], -1).sum(-1)

    def fisher_product(self, tangent: tuple[Tensor, ...]) -> tuple[Tensor, ...]:
        """Block-diagonal M: one softmax Fisher block per factor."""
        (dz,) = tangent
        parts = torch.split(dz, list(self.sizes), dim=-1)
        out = [f.fisher_product((d,))[0] for f, d in zip(self.factors(), parts, strict=True)]
        return (torch.cat(out, dim=-1),)

    def detach(self) -> FactoredCategorical:
        return FactoredCategorical(self.logits.detach(), self.sizes)


Distribution = DiagGaussian | Categorical | FactoredCategorical
