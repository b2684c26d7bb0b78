"""Evaluate a trained policy: stochastic and deterministic (mean-action) returns; videos."""

from __future__ import annotations

import contextlib
import gc
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import ArrayLike

from optexp.agent import Agent, load
from optexp.envs.base import EnvError
from optexp.envs.make import make_env
from optexp.errors import ConfigError
from optexp.run.checkpoint import atomic_write_bytes
from optexp.sampling.rollout import run_episodes

VIDEO_SUFFIXES = (".mp4", ".gif")


def eval_seed(run_seed: int) -> int:
    """The first reset seed of a run's default evaluation: episode ``i`` starts from
    ``eval_seed + i``. Runs with different seeds below :data:`DISJOINT_SEEDS` get disjoint
    start states (up to 10⁵ episodes each); larger run seeds wrap around the 31-bit seed range
    and may share starts with a smaller one. (``run_seed + 1,000,003`` made runs 0 and 1 share
    9 of their 10 starts, so every seed of a setting was scored on nearly the same starts:
    InvertedDoublePendulum-v5, 0 falls in those 10 where 100 others showed 23%.)"""
    return (1_000_003 + 100_000 * run_seed) % _SEED_SPACE


# the reset seeds evaluate() draws from, and the run seeds whose evaluations never overlap
_SEED_SPACE = 2**31 - 2**20
DISJOINT_SEEDS = (_SEED_SPACE - 1_000_003) // 100_000


def evaluate(
    run_dir: str | Path,
    episodes: int = 10,
    modes: tuple[str, ...] = ("stochastic", "deterministic"),
    seed: int | None = None,
) -> dict[str, dict[str, float]]:
    """Run ``episodes`` full episodes per mode with the run's newest good checkpoint.

    ``seed`` (default :func:`eval_seed` of the run's seed) is the first episode's reset seed.
    Published numbers mix the two modes (ANCHORS.md: SB3's Hopper gives 2400 deterministic and
    1110 stochastic for the same policy), so both are reported by default.

    Returns:
        ``{mode: {"return_mean", "return_std", "length_mean", "episodes", "falls"}}``
        (undiscounted, raw environment rewards; ``falls``: the episodes that ended by
        termination, not by the time limit); also written to ``eval.json`` in the run folder.
    """
    if isinstance(episodes, bool) or not isinstance(episodes, int) or not 1 <= episodes <= 10**6:
        raise ConfigError(f"episodes must be an integer in [1, 1,000,000], got {episodes!r}")
    if seed is not None and not 0 <= seed <= 2**31 - 1:
        raise ConfigError(f"seed must be an integer in [0, 2147483647], got {seed!r}")
    agent = load(run_dir)
    cfg = agent.config
    if seed is None:
        seed = eval_seed(cfg.seed)
    net = agent.net
    gen = torch.Generator().manual_seed(seed)
    out: dict[str, dict[str, float]] = {}
    for mode in modes:
        returns, lengths, falls = [], [], 0
        remaining = episodes
        round_seed = seed
        while remaining > 0:
            n = min(remaining, 16)
            env = make_env(cfg.env, n, backend=cfg.vec_env, **cfg.env_kwargs)
            obs = env.reset(seed=round_seed)
            round_seed += n

            def act(t: int, o: np.ndarray, mode: str = mode) -> np.ndarray:
                x = torch.from_numpy(o)
                if mode == "deterministic":
                    return net(x).numpy()
                return net.bound(net.policy(net.normalized(x)).sample(gen)).numpy()

            try:
                with torch.inference_mode():
                    done = run_episodes(env, obs, act, score=True)
            finally:
                env.close()
            returns += done.returns.tolist()
            lengths += done.lengths.tolist()
            falls += int(done.terminated.sum())
            remaining -= n
        out[mode] = {
            "return_mean": float(np.mean(returns)),
            "return_std": float(np.std(returns)),
            "length_mean": float(np.mean(lengths)),
            "episodes": float(len(returns)),
            "falls": float(falls),
        }
    atomic_write_bytes(Path(run_dir) / "eval.json", json.dumps(out, indent=2).encode())
    return out


def can_create_in(folder: Path) -> bool:
    """Whether a file can really be created in ``folder`` (``os.access`` says yes for root,
    and for /proc)."""
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".optexp-probe-"):
            return True
    except OSError:
        return False


def check_video_path(path: str | Path) -> Path:
    """Refuse a video path with an unknown suffix or an unwritable folder (before any work)."""
    p = Path(path)
    if p.is_dir():
        raise ConfigError(f"--video {str(p)!r} is a folder: give a file name")
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        raise ConfigError(
            f"--video {str(p)!r}: unsupported format {p.suffix or '(none)'!r}; use .mp4 or .gif"
        )
    parent = p.absolute().parent
    if not parent.is_dir() or not os.access(parent, os.W_OK) or not can_create_in(parent):
        raise ConfigError(f"--video {str(p)!r}: folder {str(parent)!r} is missing or not writable")
    if p.suffix.lower() == ".mp4":
        try:
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ConfigError(
                "--video .mp4 needs imageio-ffmpeg: pip install 'optexp[video]' (or use .gif)"
            ) from None
    return p


def _cartpole_frame(state: np.ndarray, w: int = 480, h: int = 240) -> np.ndarray:
    """An RGB frame ``[h, w, 3]`` of the embedded cart-pole (cart, pole, track)."""
    img = np.full((h, w, 3), 255, np.uint8)
    scale = w / 4.8 * 0.9
    ground = int(h * 0.7)
    img[ground, :] = 0
    cx = int(w / 2 + state[0] * scale)
    x0, x1 = max(cx - 25, 0), min(cx + 25, w)
    img[ground - 15 : ground + 1, x0:x1] = (40, 40, 40)
    s = np.linspace(0.0, 1.0, 200)
    length = 0.5 * 2 * scale  # pole length 2 × half-length 0.5
    px = (cx + s * length * math.sin(state[2])).astype(int)
    py = (ground - 15 - s * length * math.cos(state[2])).astype(int)
    for dx in (-2, -1, 0, 1, 2):
        ok = (px + dx >= 0) & (px + dx < w) & (py >= 0) & (py < h)
        img[py[ok], px[ok] + dx] = (200, 120, 60)
    return img


def record_video(
    agent: Agent, path: str | Path, episodes: int = 1, seed: int = 0, max_frames: int = 3000
) -> dict[str, Any]:
    """Record ``episodes`` deterministic episodes into ``path`` (.mp4 or .gif).

    Gymnasium environments render with ``render_mode="rgb_array"`` (MuJoCo headless: set
    ``MUJOCO_GL=egl``, the default here, or ``osmesa``); the embedded cart-pole is drawn by
    :func:`_cartpole_frame`.
    """
    import imageio.v2 as imageio

    path = check_video_path(path)
    cfg = agent.config
    frames: list[ArrayLike] = []  # [H, W, 3] uint8 images
    returns: list[float] = []
    if cfg.env == "ContinuousCartPole-v0":
        venv = make_env(cfg.env, 1, seed=seed, **cfg.env_kwargs)
        obs = venv.reset(seed=seed)
        for _ in range(episodes):
            ret, done = 0.0, False
            while not done and len(frames) < max_frames:
                frames.append(_cartpole_frame(venv.state[0]))  # type: ignore[attr-defined]
                res = venv.step(agent.predict(obs))
                ret += float(res.score[0])
                done = bool(res.terminated[0] or res.truncated[0])
                obs = res.obs
            returns.append(ret)
        venv.close()
    else:
        returns = _render_episodes(
            cfg.env, cfg.env_kwargs, agent, episodes, seed, max_frames, frames
        )
    try:
        if path.suffix.lower() == ".mp4":
            imageio.mimwrite(path, frames, fps=_fps(cfg.env), macro_block_size=1)
        else:
            imageio.mimwrite(path, frames, duration=1000 / _fps(cfg.env), loop=0)
    except (OSError, RuntimeError, ValueError) as e:
        raise ConfigError(f"cannot write video {str(path)!r}: {_first(e)}") from None
    return {"frames": len(frames), "returns": returns, "path": str(path)}


def check_renders(env_id: str, kwargs: dict[str, Any]) -> None:
    """Render one frame of ``env_id`` (before any evaluation episode, so a missing renderer
    costs nothing and leaves eval.json alone); raise one-line :class:`EnvError` if it cannot."""
    if env_id != "ContinuousCartPole-v0":
        _render_episodes(env_id, kwargs, None, 1, 0, 1, [])


def _first(e: BaseException) -> str:
    return (str(e).splitlines() or [type(e).__name__])[0][:300]


def _render_error(env_id: str, e: BaseException, mujoco: bool) -> EnvError:
    text = _first(e)
    if "pygame" in text:
        hint = "; pip install 'optexp[video]' (pygame draws Gymnasium's classic-control tasks)"
    elif mujoco or "GL" in text:
        gl = os.environ.get("MUJOCO_GL", "")
        hint = f"; MuJoCo renders headless with MUJOCO_GL=egl (MUJOCO_GL is {gl!r} here)"
    else:
        hint = ""
    return EnvError(f"{env_id} could not render ({type(e).__name__}: {text}){hint}")


def _render_episodes(
    env_id: str,
    kwargs: dict[str, Any],
    agent: Agent | None,
    episodes: int,
    seed: int,
    max_frames: int,
    frames: list[ArrayLike],
) -> list[float]:
    """Deterministic episodes of a Gymnasium env with ``render_mode="rgb_array"``, frames
    appended to ``frames``; ``agent`` None: one frame after reset only (a probe)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    returns: list[float] = []
    err: EnvError | None = None
    env = None
    hook = sys.unraisablehook
    try:
        env = _render_env(env_id, kwargs)
        for k in range(episodes):
            obs, _ = env.reset(seed=seed + k)
            ret, done = 0.0, False
            while not done and len(frames) < max_frames:
                frame = env.render()
                if frame is None:
                    raise EnvError(f"{env_id} rendered no frame (render_mode rgb_array)")
                frames.append(np.asarray(frame))
                if agent is None:
                    break
                obs, r, term, trunc, _ = env.step(agent.predict(obs))
                ret += float(r)
                done = bool(term or trunc)
            returns.append(ret)
    except EnvError:
        raise
    except Exception as e:  # a renderer failure (no GL context, no pygame, ...)
        sys.unraisablehook = lambda _u: None  # the half-built renderer dies with ``e``: its
        # __del__ would print "Exception ignored" tracebacks
        mujoco = env is not None and hasattr(getattr(env, "unwrapped", env), "mujoco_renderer")
        err = _render_error(env_id, e, mujoco)
    finally:
        if env is not None:
            with contextlib.suppress(Exception):
                env.close()
    if err is not None:  # raised here, outside the handler, so nothing keeps the failed
        env = None  # renderer alive until exit
        try:
            gc.collect()
        finally:
            sys.unraisablehook = hook
        raise err
    return returns


def _fps(env_id: str) -> int:
    if env_id == "ContinuousCartPole-v0":
        return 50  # τ = 0.02 s
    try:
        import gymnasium as gym

        return int(gym.spec(env_id).kwargs.get("render_fps") or 30)
    except Exception:
        return 30


def _render_env(env_id: str, kwargs: dict[str, Any]) -> Any:
    import gymnasium as gym

    from optexp.envs.make import _resolve_module_attr

    try:
        if ":" in env_id and env_id not in gym.registry:
            kind, target = _resolve_module_attr(env_id)
            if kind == "callable":
                return target(render_mode="rgb_array", **kwargs)
            env_id = target
        return gym.make(env_id, render_mode="rgb_array", **kwargs)
    except gym.error.DependencyNotInstalled as e:
        raise EnvError(f"{env_id} cannot render: {str(e).splitlines()[0]}") from None
    except TypeError as e:
        raise EnvError(f"{env_id} cannot render with render_mode='rgb_array': {e}") from None
