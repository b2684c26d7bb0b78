"""Policy-gradient bias/variance meter: the (γ, λ) trade-off of chapter 4, measured.

For a fixed policy π_θold and a fixed value function V, each batch of ``M`` fresh trajectories
gives one GAE policy-gradient estimate per (γ, λ):

    ĝ(γ, λ) = ∇_θ (1/M) Σ_n Σ_t π_θ(a_nt|s_nt)/π_θold(a_nt|s_nt) · Â_nt^GAE(γ,λ)  at θ = θold,

the gradient of Eq. (35)'s surrogate (:func:`optexp.algos.trpo.surrogate_loss`, a mean over the
batch's B samples) scaled by B/M, i.e. summed over each trajectory's steps and averaged over
trajectories, so that its expectation is comparable to the gradient of the undiscounted objective
η(θ) = E[Σ_t r_t] (Eq. 35's own per-sample mean differs from it by the factor B/M).

The reference g = ∇η comes from ``reference_batches`` further batches with the unbiased estimator
Σ_t ∇log π(a_t|s_t) (Σ_{t'≥t} r_t' − V(s_t)): undiscounted returns to the episode's end, a time
limit included (η is the capped episode's return, the number training curves report), with the
fixed V as a baseline (a state-only baseline adds no bias). Then, over ``num_batches`` batches,

* bias(γ, λ) = ‖mean ĝ(γ, λ) − g‖, and ``bias_noise``: the norm that sampling noise alone would
  give (√(Σ_p se_p² of the mean plus the reference's)); a bias well above it is real;
* variance(γ, λ) = tr Cov[ĝ(γ, λ)], the per-batch variance summed over parameters, with its
  standard error.

Every estimate uses fresh episodes from the environment's start distribution, so no state restore
is needed and any :class:`~optexp.envs.base.VecEnv` works. The policy and V see the raw
observations (wrap a normalizer into them if they were trained with one).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn

from optexp.algos.trpo import surrogate_loss
from optexp.core.advantages import discounted_returns, gae
from optexp.core.networks import flat_grad
from optexp.envs.base import StepResult, VecEnv
from optexp.sampling.rollout import run_episodes


@dataclass(frozen=True, kw_only=True)
class PGVarResult:
    """The meter's output; ``G = len(gammas)``, ``L = len(lams)``, ``P`` policy parameters.

    Attributes:
        gammas, lams: the grid, ``[G]`` and ``[L]``.
        reference_grad: g ≈ ∇η, ``[P]``; reference_se: its standard error per parameter ``[P]``.
        mean_grad: mean ĝ over the batches, ``[G, L, P]``; mean_grad_se: its standard error.
        bias: ‖mean ĝ − g‖, ``[G, L]``; bias_noise: its expected size from noise alone.
        variance: tr Cov[ĝ] per batch, ``[G, L]``; variance_se: its standard error.
        num_batches, trajectories_per_batch, reference_batches: the sample sizes.
        mean_episode_length: over all sampled episodes.
    """

    gammas: np.ndarray
    lams: np.ndarray
    reference_grad: np.ndarray
    reference_se: np.ndarray
    mean_grad: np.ndarray
    mean_grad_se: np.ndarray
    bias: np.ndarray
    bias_noise: np.ndarray
    variance: np.ndarray
    variance_se: np.ndarray
    num_batches: int
    trajectories_per_batch: int
    reference_batches: int
    mean_episode_length: float


@dataclass(frozen=True, kw_only=True)
class Episodes:
    """``M`` complete episodes, time-major and padded: ``alive [T, M]`` marks real steps."""

    obs: Tensor  # [T, M, obs_dim]
    next_obs: Tensor  # [T, M, obs_dim], the state reached (before any reset)
    actions: Tensor  # [T, M, ...]
    rewards: Tensor  # [T, M] float64, 0 on padding
    terminated: Tensor  # [T, M] bool
    truncated: Tensor  # [T, M] bool
    alive: Tensor  # [T, M] bool


def sample_episodes(
    env: VecEnv, policy: nn.Module, generator: torch.Generator, max_episode_steps: int
) -> Episodes:
    """One episode from each of the ``env.num_envs`` environments, from a fresh (unseeded) reset.

    Actions are sampled from ``policy`` with ``generator``; steps after a copy's episode ended are
    padding (``alive`` False, reward 0). Raises ``ValueError`` if an episode runs past
    ``max_episode_steps``.
    """
    obs, next_obs, actions, rewards, term, trunc, live = [], [], [], [], [], [], []

    def act(t: int, o: np.ndarray) -> np.ndarray:
        a = policy(torch.as_tensor(o, dtype=torch.float32)).sample(generator)
        actions.append(a)
        return a.numpy()

    def record(t: int, o: np.ndarray, res: StepResult, alive: np.ndarray) -> None:
        obs.append(np.asarray(o, dtype=np.float32))
        next_obs.append(np.asarray(res.final_obs, dtype=np.float32))
        rewards.append(np.where(alive, res.rewards, 0.0))
        term.append(res.terminated & alive)
        trunc.append(res.truncated & alive)
        live.append(alive.copy())

    with torch.no_grad():
        out = run_episodes(env, env.reset(), act, max_steps=max_episode_steps, on_step=record)
    if out.alive.any():
        raise ValueError(
            f"an episode ran past max_episode_steps={max_episode_steps}: the objective needs "
            "episodes that end (give the environment a time limit, or raise max_episode_steps)"
        )
    return Episodes(
        obs=torch.from_numpy(np.stack(obs)),
        next_obs=torch.from_numpy(np.stack(next_obs)),
        actions=torch.stack(actions),
        rewards=torch.from_numpy(np.stack(rewards)).to(torch.float64),
        terminated=torch.from_numpy(np.stack(term)),
        truncated=torch.from_numpy(np.stack(trunc)),
        alive=torch.from_numpy(np.stack(live)),
    )


def _values(value_fn: Callable[[Tensor], Tensor], obs: Tensor) -> Tensor:
    """V on ``[T, M, obs_dim]`` -> ``[T, M]`` float64."""
    T, M = obs.shape[:2]
    with torch.no_grad():
        v = value_fn(obs.reshape(T * M, *obs.shape[2:]))
    if v.numel() != T * M:
        raise ValueError(
            f"value_fn must map [B, obs_dim] to [B] values, got shape {tuple(v.shape)}"
        )
    return v.reshape(T, M).to(torch.float64)


def _surrogate_gradients(
    policy: nn.Module, traj: Episodes, advantages: Sequence[Tensor]
) -> np.ndarray:
    """∇_θ of Eq. (35)'s surrogate at θold for each ``[T, M]`` advantage, × B/M: ``[C, P]``."""
    params = [p for p in policy.parameters() if p.requires_grad]
    mask = traj.alive
    obs, actions = traj.obs[mask], traj.actions[mask]
    scale = obs.shape[0] / traj.alive.shape[1]  # B / M: Σ over steps, mean over trajectories
    dist = policy(obs)
    logp_old = dist.log_prob(actions).detach()
    out = []
    for i, adv in enumerate(advantages):
        a = adv[mask].to(logp_old.dtype)
        # Eq. (35): L(θ) = mean_n π_θ/π_θold · Â_n; its gradient at θold
        loss = surrogate_loss(dist, logp_old, actions, a) * scale
        out.append(flat_grad(loss, params, retain_graph=i < len(advantages) - 1))
    return torch.stack(out).double().numpy()


def measure_pg_bias_variance(
    *,
    policy: nn.Module,
    value_fn: Callable[[Tensor], Tensor],
    env: VecEnv,
    gammas: Sequence[float],
    lams: Sequence[float],
    num_batches: int = 100,
    reference_batches: int = 500,
    max_episode_steps: int = 10_000,
    seed: int = 0,
) -> PGVarResult:
    """Bias and variance of the GAE policy gradient over a (γ, λ) grid (see the module docstring).

    Args:
        policy: maps ``obs [B, obs_dim]`` to a distribution with ``sample`` and ``log_prob``;
            θold is its current parameters (not changed).
        value_fn: the fixed V, ``[B, obs_dim] -> [B]`` (e.g. a fitted
            :class:`~optexp.models.values.ValueFunction`).
        env: the task; one batch is one episode from each of its ``num_envs`` copies (the
            thesis's cart-pole: 20 trajectories per batch). Reset (unseeded) before each batch.
        gammas, lams: the grid, each value in [0, 1].
        num_batches: batches for the GAE estimates (≥ 2).
        reference_batches: further batches for the reference gradient (≥ 2).
        max_episode_steps: a guard: an episode longer than this raises ``ValueError``.
        seed: seeds the environment's first reset and the action noise.

    Returns:
        A :class:`PGVarResult`.
    """
    gam = np.asarray(gammas, dtype=np.float64)
    lam = np.asarray(lams, dtype=np.float64)
    for name, grid in (("gammas", gam), ("lams", lam)):
        if grid.ndim != 1 or grid.size == 0 or ((grid < 0) | (grid > 1)).any():
            raise ValueError(f"{name} must be a non-empty list of values in [0, 1], got {grid}")
    for name, n in (("num_batches", num_batches), ("reference_batches", reference_batches)):
        if n < 2:
            raise ValueError(f"{name} must be >= 2 (a standard error needs two batches), got {n}")
    generator = torch.Generator().manual_seed(seed)
    env.reset(seed=seed)
    lengths: list[int] = []

    def sample() -> tuple[Episodes, Tensor, Tensor]:
        traj = sample_episodes(env, policy, generator, max_episode_steps)
        lengths.extend(traj.alive.sum(0).tolist())
        return traj, _values(value_fn, traj.obs), _values(value_fn, traj.next_obs)

    # reference: undiscounted returns to the episode's end, baseline V(s_t)
    ref = []
    for _ in range(reference_batches):
        traj, v, _ = sample()
        ends = traj.terminated | traj.truncated
        no_cut = torch.zeros_like(ends)  # every episode end, a time limit too, ends η's sum
        ret = discounted_returns(traj.rewards, torch.zeros_like(v), ends, no_cut, 1.0)
        ref.append(_surrogate_gradients(policy, traj, [ret - v])[0])
    ref_arr = np.stack(ref)  # [R_ref, P]
    g_ref = ref_arr.mean(0)
    g_ref_se = ref_arr.std(0, ddof=1) / np.sqrt(reference_batches)

    cells = [(g, lm) for g in gam for lm in lam]
    est = []
    for _ in range(num_batches):
        traj, v, nv = sample()
        advs = [
            gae(traj.rewards, v, nv, traj.terminated, traj.truncated, float(g), float(lm))
            for g, lm in cells
        ]  # Eq. (26)
        est.append(_surrogate_gradients(policy, traj, advs))
    est_arr = np.stack(est).reshape(num_batches, gam.size, lam.size, -1)  # [R, G, L, P]
    mean = est_arr.mean(0)
    var_p = est_arr.var(0, ddof=1)
    sq_dev = ((est_arr - mean) ** 2).sum(-1)  # [R, G, L]
    return PGVarResult(
        gammas=gam,
        lams=lam,
        reference_grad=g_ref,
        reference_se=g_ref_se,
        mean_grad=mean,
        mean_grad_se=np.sqrt(var_p / num_batches),
        bias=np.linalg.norm(mean - g_ref, axis=-1),
        bias_noise=np.sqrt((var_p / num_batches + g_ref_se**2).sum(-1)),
        variance=var_p.sum(-1),
        variance_se=sq_dev.std(0, ddof=1) / np.sqrt(num_batches),
        num_batches=num_batches,
        trajectories_per_batch=env.num_envs,
        reference_batches=reference_batches,
        mean_episode_length=float(np.mean(lengths)),
    )


def plot_pgvar(result: PGVarResult, path: str | Path, *, title: str | None = None) -> Path:
    """Heat maps of bias and variance over (λ, γ), side by side, written to ``path`` (PNG).

    Colours are log10 of each quantity; each cell is annotated with its value. Returns the path.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.4), constrained_layout=True)
    panels = (
        ("bias ‖E ĝ − ∇η‖", result.bias),
        ("variance tr Cov ĝ (per batch)", result.variance),
    )
    for ax, (name, z) in zip(axes, panels, strict=True):
        im = ax.imshow(
            np.log10(np.maximum(z, 1e-300)), origin="lower", aspect="auto", cmap="viridis"
        )
        ax.set_xticks(range(result.lams.size), [f"{x:g}" for x in result.lams])
        ax.set_yticks(range(result.gammas.size), [f"{x:g}" for x in result.gammas])
        ax.set_xlabel("λ")
        ax.set_ylabel("γ")
        ax.set_title(name)
        for i in range(result.gammas.size):
            for j in range(result.lams.size):
                ax.text(j, i, f"{z[i, j]:.3g}", ha="center", va="center", color="w", fontsize=7)
        fig.colorbar(im, ax=ax, label="log10")
    fig.suptitle(
        title
        or (
            f"GAE policy gradient vs ∇η: {result.num_batches} batches of "
            f"{result.trajectories_per_batch} trajectories, reference "
            f"{result.reference_batches} batches"
        )
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
