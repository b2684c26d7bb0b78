"""Second-order machinery shared by TRPO, value fitting and SCG optimizers (sec. 3.12)."""

from optexp.core.optim.conjugate_gradient import CGResult, conjugate_gradient
from optexp.core.optim.fisher import analytic_fvp, kl_hessian_fvp, subsample_indices
from optexp.core.optim.trust_region import TrustRegionResult, trust_region_step

__all__ = [
    "CGResult",
    "TrustRegionResult",
    "analytic_fvp",
    "conjugate_gradient",
    "kl_hessian_fvp",
    "subsample_indices",
    "trust_region_step",
]
