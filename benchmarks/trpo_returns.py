"""Sample-efficiency benchmark: optexp TRPO vs Stable-Baselines3-contrib TRPO at equal budgets.

Run one (library, env, seed) per call, so runs can go in parallel or on other machines:

    python benchmarks/trpo_returns.py run --lib optexp --env Hopper-v5 --steps 1000000 --seed 0
    python benchmarks/trpo_returns.py run --lib sb3 --env Hopper-v5 --steps 1000000 --seed 0
    python benchmarks/trpo_returns.py summary --plot benchmarks/hopper_swimmer.png

Each run writes ``benchmarks/out/<env>/<lib>-s<seed>/`` with ``curve.csv`` (env_steps,
return_mean of the episodes that ended in each iteration/rollout, wall_time) and ``final.json``
(the mean training return over the last 10% of steps, and 10-episode evaluations with sampled and
with mean actions), and ``eval100.json``: 100 episodes per mode on other reset seeds, with the
share of episodes that ended before the time limit (10 episodes hid a 23% fall rate of a mean
action on InvertedDoublePendulum-v5: 9355 from 10, 7243 from 100). SB3's model is kept as
``model.zip`` so that it can be evaluated again. SB3-contrib runs with its defaults (1 env,
n_steps 2048, 64-64 tanh, CG 15, 10 critic epochs), as measured in ANCHORS.md; optexp runs with
its preset for the task.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).parent / "out"


def _write_curve(path: Path, rows: list[tuple[float, float, float]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["env_steps", "return_mean", "wall_time"])
        w.writerows(rows)


def _tail_mean(rows: list[tuple[float, float, float]], frac: float = 0.1) -> float:
    last = rows[-1][0]
    vals = [r for s, r, _ in rows if s >= (1 - frac) * last and not math.isnan(r)]
    return float(np.mean(vals)) if vals else math.nan


def run_optexp(env: str, steps: int, seed: int, out: Path, extra: dict) -> None:
    import optexp
    from optexp.config import make_config
    from optexp.run.evaluate import evaluate

    cfg = make_config({"env": env, "seed": seed, **extra})
    iters = -(-steps // cfg.steps_per_iter)
    run_dir = out / "run"
    if (run_dir / "config.json").exists():
        res = optexp.train(resume=run_dir, iters=iters, progress=False)
    else:
        res = optexp.train(
            env=env, seed=seed, iters=iters, out=str(run_dir), progress=False, **extra
        )
    rows = [(r["env_steps"], r["return_mean"], r["wall_time"]) for r in res.rows]
    _write_curve(out / "curve.csv", rows)
    ev = evaluate(run_dir, episodes=10)
    final = {
        "train_return_last10pct": _tail_mean(rows),
        "eval_stochastic": ev["stochastic"]["return_mean"],
        "eval_deterministic": ev["deterministic"]["return_mean"],
        "wall_time": rows[-1][2],
        "env_steps": rows[-1][0],
    }
    (out / "final.json").write_text(json.dumps(final, indent=2))
    write_eval100(out, evaluate(run_dir, episodes=EVAL_EPISODES, seed=wide_seed(seed)))


# the wide evaluation: episodes per mode on starts 5,000,000 + 1,000·seed on (disjoint across
# run seeds, and from the 10-episode evaluations': optexp's eval_seed, SB3's 10,000 + 100·seed)
EVAL_EPISODES = 100


def wide_seed(seed: int) -> int:
    """The first reset seed of a cell's 100-episode evaluation."""
    return 5_000_000 + 1_000 * seed


def write_eval100(out: Path, ev: dict) -> None:
    """``eval100.json`` from ``{mode: {"return_mean", "return_std", "length_mean", "falls"}}``."""
    (out / "eval100.json").write_text(json.dumps({"episodes": EVAL_EPISODES, **ev}, indent=2))


def run_sb3(env: str, steps: int, seed: int, out: Path, zoo: bool = False) -> None:
    import gymnasium as gym
    import torch
    from sb3_contrib import TRPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor

    torch.set_num_threads(1)
    rows: list[tuple[float, float, float]] = []
    t0 = time.perf_counter()

    class Curve(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.ended: list[float] = []

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.ended.append(info["episode"]["r"])
            return True

        def _on_rollout_end(self) -> None:
            r = float(np.mean(self.ended)) if self.ended else math.nan
            rows.append((float(self.num_timesteps), r, time.perf_counter() - t0))
            self.ended = []

    if zoo:
        # rl-baselines3-zoo hyperparams/trpo.yml, "mujoco-defaults" (Ant/Hopper/Walker2d-v4;
        # Swimmer adds gamma 0.9999): normalize: true (VecNormalize obs + reward), n_envs 2.
        from stable_baselines3.common.env_util import make_vec_env
        from stable_baselines3.common.vec_env import VecNormalize

        venv = VecNormalize(make_vec_env(env, n_envs=2, seed=seed))
        kwargs = dict(
            batch_size=128,
            n_steps=1024,
            gamma=0.9999 if env.startswith("Swimmer") else 0.99,
            gae_lambda=0.95,
            sub_sampling_factor=1,
            cg_max_steps=25,
            cg_damping=0.1,
            n_critic_updates=20,
            learning_rate=1e-3,
        )
        model = TRPO("MlpPolicy", venv, seed=seed, verbose=0, **kwargs)
    else:
        venv = None
        model = TRPO("MlpPolicy", Monitor(gym.make(env)), seed=seed, verbose=0)
    model.learn(total_timesteps=steps, callback=Curve())
    _write_curve(out / "curve.csv", rows)
    if venv is not None:
        venv.training = False
    model.save(out / "model.zip")
    if venv is not None:
        venv.save(str(out / "vecnormalize.pkl"))

    def episodes(det: bool, seeds: range) -> tuple[list[float], list[bool]]:
        e = gym.make(env)
        rets, fell = [], []
        for k in seeds:
            o, _ = e.reset(seed=k)
            done, ret, term = False, 0.0, False
            while not done:
                obs_in = venv.normalize_obs(o) if venv is not None else o
                a, _ = model.predict(obs_in, deterministic=det)
                o, r, term, trunc, _ = e.step(a)
                ret += float(r)
                done = term or trunc
            rets.append(ret)
            fell.append(bool(term))
        return rets, fell

    evals, wide = {}, {}
    for mode, det in (("stochastic", False), ("deterministic", True)):
        first = 10_000 + seed * 100
        evals[mode] = float(np.mean(episodes(det, range(first, first + 10))[0]))
        start = wide_seed(seed)
        rets, fell = episodes(det, range(start, start + EVAL_EPISODES))
        wide[mode] = {
            "return_mean": float(np.mean(rets)),
            "return_std": float(np.std(rets)),
            "falls": int(sum(fell)),
        }
    final = {
        "train_return_last10pct": _tail_mean(rows),
        "eval_stochastic": evals["stochastic"],
        "eval_deterministic": evals["deterministic"],
        "wall_time": rows[-1][2],
        "env_steps": rows[-1][0],
    }
    (out / "final.json").write_text(json.dumps(final, indent=2))
    write_eval100(out, wide)


def summary(plot: str | None) -> None:
    tasks = sorted(p for p in OUT.iterdir() if p.is_dir()) if OUT.is_dir() else []
    lines = [
        "| task | library | seeds | training return (last 10%) | eval, sampled actions |"
        " eval, mean action | mean action, every seed | wall time per run (s) | steps/s |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    curves: dict[str, dict[str, list[list[tuple[float, float]]]]] = {}
    for task in tasks:
        libs = sorted({d.name.rsplit("-s", 1)[0] for d in task.iterdir() if d.is_dir()})
        for lib in libs:
            finals = []
            for d in sorted(task.glob(f"{lib}-s*")):
                # "optexp-s*" also matches "optexp-sb3like-s1": keep the exact tag only
                if d.name.rsplit("-s", 1)[0] == lib and (d / "final.json").is_file():
                    finals.append(json.loads((d / "final.json").read_text()))
                    with (d / "curve.csv").open() as f:
                        rows = [
                            (float(r["env_steps"]), float(r["return_mean"] or "nan"))
                            for r in csv.DictReader(f)
                        ]
                    curves.setdefault(task.name, {}).setdefault(lib, []).append(rows)
            if not finals:
                continue

            def ms(key: str, finals: list[dict] = finals) -> str:
                """mean ± standard error (sample std / √n) over seeds."""
                v = [f[key] for f in finals]
                se = statistics.stdev(v) / math.sqrt(len(v)) if len(v) > 1 else math.nan
                return f"{statistics.mean(v):.0f} ± {se:.0f}"

            each = ", ".join(f"{f['eval_deterministic']:.0f}" for f in finals)
            wall = statistics.mean(f["wall_time"] for f in finals)
            rate = statistics.mean(f["env_steps"] / f["wall_time"] for f in finals)
            lines.append(
                f"| {task.name} | {lib} | {len(finals)} | {ms('train_return_last10pct')}"
                f" | {ms('eval_stochastic')} | {ms('eval_deterministic')}"
                f" | {each}"
                f" | {wall:.0f} |"
                f" {rate:.0f} |"
            )
    print("\n".join(lines))
    if plot and curves:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, len(curves), figsize=(5.5 * len(curves), 3.8), dpi=90)
        axes = np.atleast_1d(axes)
        for ax, (task, libs) in zip(axes, sorted(curves.items()), strict=True):
            for i, (lib, runs) in enumerate(sorted(libs.items())):
                grid = np.linspace(0, min(r[-1][0] for r in runs), 100)
                ys = []
                for r in runs:
                    s = np.array([x for x, y in r if not math.isnan(y)])
                    y = np.array([y for x, y in r if not math.isnan(y)])
                    ys.append(np.interp(grid, s, y))
                ys = np.array(ys)
                m = ys.mean(0)
                ax.plot(grid, m, color=f"C{i}", label=f"{lib} ({len(runs)} seeds)")
                if len(runs) > 1:
                    ax.fill_between(grid, ys.min(0), ys.max(0), color=f"C{i}", alpha=0.2)
            ax.set_title(task)
            ax.set_xlabel("environment steps")
            ax.set_ylabel("training return")
            ax.grid(alpha=0.3)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(plot)
        print(f"plot: {plot}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("--lib", choices=["optexp", "sb3", "sb3zoo"], required=True)
    r.add_argument("--env", default="Hopper-v5")
    r.add_argument("--steps", type=int, default=1_000_000)
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--tag", default="", help="suffix for the run folder (ablations)")
    r.add_argument(
        "--set",
        nargs="*",
        default=[],
        metavar="KEY=VALUE",
        help="optexp config overrides (ablations)",
    )
    s = sub.add_parser("summary")
    s.add_argument("--plot", default=None)
    args = ap.parse_args()
    if args.cmd == "summary":
        summary(args.plot)
        return
    out = OUT / args.env / f"{args.lib}{args.tag}-s{args.seed}"
    out.mkdir(parents=True, exist_ok=True)
    if args.lib == "optexp":
        extra = dict(kv.split("=", 1) for kv in args.set)
        run_optexp(args.env, args.steps, args.seed, out, extra)
    else:
        run_sb3(args.env, args.steps, args.seed, out, zoo=args.lib == "sb3zoo")
    print((out / "final.json").read_text())


if __name__ == "__main__":
    main()
