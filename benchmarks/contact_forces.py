"""Issue 21, item 5: the contact-force term per step, clipped and unclipped.

For the walker, the biped and the quadruped (``ThesisWalker2d-v0``, ``ThesisHumanoid-v0``,
``ThesisAnt-v0``) under the zero action (standing/falling still) and uniformly random actions,
and under trained policies (``--trained task=RUN_DIR``: a run folder's latest checkpoint, mean
actions), records every step's ‖f‖² = Σ_bodies ‖F_b‖² (N²) raw and with each component clipped
to ±1 N (the default ``impact_clip``), the largest force component |F| (N), and the term as the
reward pays it (weight × clipped ‖f‖²), and prints quantiles over steps.

    python benchmarks/contact_forces.py --steps 3000 --json benchmarks/contact_forces.json
    python benchmarks/contact_forces.py --trained walker=RUN biped=RUN --json ...trained.json
"""

from __future__ import annotations

import argparse
import json

import gymnasium as gym
import numpy as np

import optexp.envs  # noqa: F401  (registers the Thesis* ids)
from optexp.envs import locomotion_envs

TASKS = {"walker": "ThesisWalker2d-v0", "biped": "ThesisHumanoid-v0", "quadruped": "ThesisAnt-v0"}


def measure(
    env_id: str, policy: str, steps: int, seed: int, agent: object | None = None
) -> dict[str, list[float]]:
    """``policy``: ``zero``, ``uniform`` or ``trained`` (``agent.predict``, mean actions)."""
    rec: dict[str, list[float]] = {
        "raw": [], "clipped": [], "max_component": [], "paid": [], "excess": [], "excess_paid": []
    }  # fmt: skip
    real = locomotion_envs.impact_penalty
    env = gym.make(env_id)
    model = env.unwrapped.model  # type: ignore[attr-defined]
    robot_weight = float(model.body_mass.sum()) * 9.81  # N: the static support load, standing

    def spy(forces: np.ndarray, weight: float, clip: float | None) -> float:
        f = np.asarray(forces, dtype=float)
        rec["raw"].append(float((f**2).sum()))
        rec["clipped"].append(float((np.clip(f, -1.0, 1.0) ** 2).sum()))
        rec["max_component"].append(float(np.abs(f).max()) if f.size else 0.0)
        out = real(forces, weight, clip)
        rec["paid"].append(-out)
        # the candidate "strong impacts only" form: Σ_b max(‖F_b‖ − W, 0)², W the robot's weight
        over = np.maximum(np.linalg.norm(f.reshape(-1, 3), axis=1) - robot_weight, 0.0)
        rec["excess"].append(float((over**2).sum()))
        rec["excess_paid"].append(weight * rec["excess"][-1])
        return out

    locomotion_envs.impact_penalty = spy
    try:
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        obs, _ = env.reset(seed=seed)
        lengths, n = [], 0
        for _ in range(steps):
            if policy == "zero":
                a = np.zeros(env.action_space.shape)
            elif policy == "trained":
                a = agent.predict(obs, deterministic=True)  # type: ignore[attr-defined]
            else:
                a = rng.uniform(env.action_space.low, env.action_space.high)
            obs, _, term, trunc, _ = env.step(a)
            n += 1
            if term or trunc:
                lengths.append(n)
                n = 0
                obs, _ = env.reset()
        env.close()
    finally:
        locomotion_envs.impact_penalty = real
    rec["episode_length_mean"] = [float(np.mean(lengths)) if lengths else float(steps)]
    rec["robot_weight"] = [robot_weight]
    return rec


def quantiles(x: list[float]) -> str:
    q = np.quantile(np.asarray(x), [0.5, 0.9, 0.99, 1.0])
    return " / ".join(f"{v:.3g}" for v in q)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    ap.add_argument(
        "--trained", nargs="*", default=[], metavar="TASK=RUN",
        help="measure only these tasks under the run folder's latest policy (mean actions)",
    )  # fmt: skip
    args = ap.parse_args()
    trained = dict(t.split("=", 1) for t in args.trained)
    bad = sorted(set(trained) - set(TASKS))
    if bad:
        raise SystemExit(f"--trained: unknown task {bad[0]!r}; use one of {', '.join(TASKS)}")
    out = {}
    print(
        "| task | policy | ep. length | raw ‖f‖² (N²) median / 90% / 99% / max | clipped ‖f‖² "
        "median / 90% / 99% / max | largest |F| (N) median / 99% | term paid per step, mean "
        "| excess over weight: steps > 0, paid per step (mean) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for task, env_id in TASKS.items():
        if trained and task not in trained:
            continue
        policies = ("trained",) if trained else ("zero", "uniform")
        for policy in policies:
            agent = None
            if policy == "trained":
                import optexp

                agent = optexp.load(trained[task])
            r = measure(env_id, policy, args.steps, args.seed, agent)
            out[f"{task}/{policy}"] = {
                "episode_length_mean": r["episode_length_mean"][0],
                **{k: np.quantile(r[k], [0.5, 0.9, 0.99, 1.0]).tolist()
                   for k in ("raw", "clipped", "max_component", "paid", "excess")},
                "robot_weight": r["robot_weight"][0],
                "excess_paid_mean": float(np.mean(r["excess_paid"])),
                "excess_nonzero_frac": float(np.mean(np.asarray(r["excess"]) > 0)),
                "paid_mean": float(np.mean(r["paid"])),
                "clipped_saturated_frac": float(np.mean(np.asarray(r["max_component"]) >= 1.0)),
            }  # fmt: skip
            mc = np.quantile(r["max_component"], [0.5, 0.99])
            print(
                f"| {task} | {policy} | {r['episode_length_mean'][0]:.0f} | {quantiles(r['raw'])} "
                f"| {quantiles(r['clipped'])} | {mc[0]:.3g} / {mc[1]:.3g} | "
                f"{np.mean(r['paid']):.3g} | {np.mean(np.asarray(r['excess']) > 0):.1%}, "
                f"{np.mean(r['excess_paid']):.3g} |"
            )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(
                {"steps": args.steps, "seed": args.seed, "trained": trained, "rows": out},
                f,
                indent=2,
            )


if __name__ == "__main__":
    main()
