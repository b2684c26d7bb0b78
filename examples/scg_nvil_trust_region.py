"""Beyond the thesis (its sec. 5.7 suggests it): a KL-constrained natural step on NVIL's q.

The SBN-200 of ``nvil.py`` (with baselines) is trained two ways from the same initialization:

* Adam (3e-4) on every parameter, the NVIL recipe;
* Adam on the generative model and the baselines, and on the inference network φ a
  trust-region step from ``optexp.core.optim.trust_region.trust_region_step`` (the same code as
  TRPO's policy step):
  maximize the importance-sampled surrogate ``−scg.importance_surrogate`` (the ratio form of
  Corollary 1, cf. Eq. 35) subject to ``mean_x KL(q_old(·|x) ‖ q_φ(·|x)) ≤ δ``, with the direction
  from conjugate gradient on Hessian-of-KL products (``optexp.core.optim.conjugate_gradient``).

Run ``python examples/scg_nvil_trust_region.py --seconds 60``; writes
``examples/out/nvil_trust_region.png`` and ``.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import torch
from nvil import SBN, NVILTrainer, load_digits
from torch import Tensor
from torch.distributions import Bernoulli, kl_divergence

from optexp import scg
from optexp.core.networks import flat_grad
from optexp.core.optim.trust_region import trust_region_step

HERE = os.path.dirname(os.path.abspath(__file__))


class TrustRegionNVIL(NVILTrainer):
    """NVIL with a natural (KL trust-region) step on the inference network."""

    def __init__(self, model: SBN, max_kl: float, damping: float = 0.1) -> None:
        super().__init__(model, use_baselines=True)
        inf_ids = {id(p) for p in model.inf.parameters()}
        rest = [p for g in self.opt.param_groups for p in g["params"] if id(p) not in inf_ids]
        self.opt = torch.optim.Adam(rest, lr=3e-4)
        self.max_kl, self.damping = max_kl, damping
        self.stats: list[float] = []

    def step(self, x: Tensor) -> float:
        self.graph.set_value("x", x)
        s = self.graph.sample()
        loss = s.surrogate()
        inf_params = list(self.model.inf.parameters())
        self.opt.zero_grad(set_to_none=True)
        for p in inf_params:
            p.grad = None
        loss.backward()
        g = -torch.cat([p.grad.reshape(-1) for p in inf_params])  # ascent direction of −E[cost]
        with torch.no_grad():
            old_logits = self.model.inf[0](x)

        def kl() -> Tensor:
            new = Bernoulli(logits=self.model.inf[0](x))
            return kl_divergence(Bernoulli(logits=old_logits), new).sum(-1).mean()

        def fvp(v: Tensor) -> Tensor:
            # Hessian of the mean KL at φ_old (the Fisher metric of q), by double backprop.
            gk = flat_grad(kl(), inf_params, create_graph=True)
            return flat_grad(gk @ v, inf_params) + self.damping * v

        def objective() -> Tensor:
            return -scg.importance_surrogate(s)  # samples and Q̂ of s, q and costs at current φ

        res = trust_region_step(
            self.model.inf,
            evaluate=lambda: (objective(), kl()),  # (L(φ), mean KL(q_old ‖ q_φ)), no grad
            grad=g,
            fvp=fvp,
            max_divergence=self.max_kl,
            cg_iters=10,
        )
        self.stats.append(res.divergence)
        self.opt.step()  # generative model and baselines: Adam, gradients from the old point
        return float(s.costs.detach().mean())


def run(kind: str, train_x: Tensor, test_x: Tensor, seconds: float, max_kl: float) -> dict:
    torch.manual_seed(0)
    model = SBN((784, 200), data_mean=train_x.mean(0))
    tr = NVILTrainer(model, True) if kind == "adam" else TrustRegionNVIL(model, max_kl)
    gen = torch.Generator().manual_seed(0)
    elapsed, steps, next_eval, curve = 0.0, 0, 0.0, []
    while elapsed < seconds:
        if elapsed >= next_eval:
            torch.manual_seed(5)
            curve.append((elapsed, steps, float(model.elbo(test_x).mean())))
            next_eval += 5.0
        t0 = time.perf_counter()
        tr.step(train_x[torch.randint(0, 4000, (100,), generator=gen)])
        elapsed += time.perf_counter() - t0
        steps += 1
    torch.manual_seed(5)
    curve.append((elapsed, steps, float(model.elbo(test_x).mean())))
    out = {"curve": curve, "steps": steps, "ms_per_step": 1e3 * elapsed / steps}
    if isinstance(tr, TrustRegionNVIL):
        acc = [d for d in tr.stats if d > 0]
        out["accepted_fraction"] = len(acc) / len(tr.stats)
        out["mean_kl"] = sum(acc) / max(len(acc), 1)
    print(
        f"{kind:14s} {steps} steps, {out['ms_per_step']:.2f} ms/step, held-out {curve[-1][2]:.2f}"
    )
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--max-kl", type=float, default=0.05)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=os.path.join(HERE, "out"))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    os.makedirs(args.out, exist_ok=True)
    train_x, test_x = load_digits()
    res = {
        "adam": run("adam", train_x, test_x, args.seconds, args.max_kl),
        "trust_region": run("trust_region", train_x, test_x, args.seconds, args.max_kl),
        "max_kl": args.max_kl,
    }
    with open(os.path.join(args.out, "nvil_trust_region.json"), "w") as f:
        json.dump(res, f, indent=1)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=80)
    for kind in ("adam", "trust_region"):
        t, s, e = zip(*res[kind]["curve"], strict=True)
        label = "Adam on q" if kind == "adam" else f"trust region on q (δ={args.max_kl})"
        axes[0].plot(s, e, label=label)
        axes[1].plot(t, e, label=label)
    axes[0].set_xlabel("gradient steps")
    axes[1].set_xlabel("training wall time (s)")
    for ax in axes:
        ax.set_ylabel("held-out ELBO (nats)")
        ax.grid(alpha=0.3)
        ax.legend()
    fig.suptitle("NVIL SBN-200: natural step on the inference network vs Adam")
    fig.tight_layout()
    fig.savefig(os.path.join(args.out, "nvil_trust_region.png"))
    plt.close(fig)


if __name__ == "__main__":
    main()
