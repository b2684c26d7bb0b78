"""The restorable Atari backend for vine sampling (``--vec-env ale_clone``): one Gymnasium
``AtariEnv`` + ``AtariPreprocessing`` + ``FrameStackObservation`` per copy, each of which saves
and restores its own emulator state (:mod:`optexp.envs.atari` has the options, the
preprocessing conventions, the episode seeds and action log both backends share, and the
threaded backend single path uses).
"""

from __future__ import annotations

import itertools
import sys
from typing import Any

import gymnasium as gym
import numpy as np

from optexp.envs.atari import (
    AtariOptions,
    EpisodeLog,
    check_replay,
    clip_rewards,
)
from optexp.envs.atari_actions import FactoredActions
from optexp.envs.atari_ids import is_atari_id, register_ids
from optexp.envs.backends import register_backend
from optexp.envs.base import StepResult
from optexp.errors import EnvError

_instances = itertools.count(1)


class AtariCloneVecEnv:
    """One ``AtariEnv`` + ``AtariPreprocessing`` + ``FrameStackObservation`` per copy; each
    copy saves and restores its own state (:meth:`get_env_state`).

    A state restores only into the emulator *instance* it was cloned from
    (:meth:`set_env_state` checks): in ale-py 0.12.1 restoring into a different instance
    diverged within 30 steps in about 2-3% of Q*bert and Tetris snapshots. Vine sampling
    therefore branches inside the trunk's own emulators
    (:meth:`restores_same_instance_only`). ``allow_cross_instance=True`` lifts the check (with a
    warning), e.g. to measure the divergence.
    """

    def __init__(
        self, *, env_id: str, num_envs: int, opts: AtariOptions, allow_cross_instance: bool = False
    ) -> None:
        register_ids()
        try:
            import cv2  # noqa: F401  (AtariPreprocessing resizes with OpenCV)
        except ImportError:
            raise EnvError(
                f"{env_id} with --vec-env ale_clone needs OpenCV: "
                "pip install 'optexp[atari]' (opencv-python-headless)"
            ) from None
        if not opts.maxpool or opts.fire_reset:
            raise EnvError(
                "--vec-env ale_clone always max-pools and never presses FIRE at reset "
                "(Gymnasium's AtariPreprocessing): use maxpool=true, fire_reset=false"
            )
        self.env_id = env_id
        self.opts = opts
        self.num_envs = num_envs
        self.allow_cross_instance = allow_cross_instance
        self.actions = FactoredActions.for_game(env_id, factored=opts.factored)
        self.envs: list[Any] = [self._make() for _ in range(num_envs)]  # wrapper attributes read
        self.tokens = [next(_instances) for _ in range(num_envs)]
        self.single_observation_space = self.envs[0].observation_space
        self.single_action_space = self.actions.space()
        self.frame_stack = opts.stack  # observations stack the last S frames, oldest first
        self.log = EpisodeLog(n=num_envs, base=0)
        shape = tuple(self.single_observation_space.shape or ())
        self.obs = np.zeros((num_envs, *shape), np.uint8)

    def _make(self) -> gym.Env:
        o = self.opts
        env = gym.make(
            self.env_id,
            frameskip=1,
            repeat_action_probability=o.sticky,
            full_action_space=True,
            max_num_frames_per_episode=o.max_frames,
        )
        env = gym.wrappers.AtariPreprocessing(
            env,
            noop_max=o.noop_max,
            frame_skip=o.frameskip,
            screen_size=o.size,
            terminal_on_life_loss=o.episodic_life,
            grayscale_obs=True,
        )
        return gym.wrappers.FrameStackObservation(env, o.stack, padding_type="zero")

    def _reset_one(self, i: int) -> np.ndarray:
        obs, _ = self.envs[i].reset(seed=self.log.seed(i))
        self.log.actions[i] = []
        return np.asarray(obs)

    def reset(self, seed: int | None = None) -> np.ndarray:
        self.log = EpisodeLog(n=self.num_envs, base=0 if seed is None else int(seed))
        for i in range(self.num_envs):
            self.obs[i] = self._reset_one(i)
        return self.obs.copy()

    def _step_one(self, i: int, a: int) -> tuple[np.ndarray, float, bool, bool]:
        obs, r, term, trunc, _ = self.envs[i].step(a)
        self.log.actions[i].append(a)
        return np.asarray(obs), float(r), bool(term), bool(trunc)

    def step(self, actions: np.ndarray) -> StepResult:
        return self.step_some(range(self.num_envs), actions)

    def step_some(self, idx: Any, actions: np.ndarray) -> StepResult:
        """Step only the copies ``idx`` (a sequence of m indices) with ``actions [m, k]``; the
        result has m rows (vine's branches run in some trunk emulators at a time)."""
        idx = list(idx)
        ids = self.actions.to_ale(actions)
        n = len(idx)
        score = np.zeros(n)
        term = np.zeros(n, bool)
        trunc = np.zeros(n, bool)
        final_obs = np.empty((n, *self.obs.shape[1:]), self.obs.dtype)
        for j, i in enumerate(idx):
            o, score[j], term[j], trunc[j] = self._step_one(i, int(ids[j]))
            final_obs[j] = o
            if term[j] or trunc[j]:
                self.log.episode[i] += 1
                o = self._reset_one(i)
            self.obs[i] = o
        return StepResult(
            self.obs[idx],
            clip_rewards(score, self.opts.clip_rewards),
            term,
            trunc & ~term,
            final_obs,
            scores=score,
        )

    # -- save and restore one emulator (vine) -------------------------------------------------
    def supports_state_restore(self) -> bool:
        return True

    def restores_same_instance_only(self) -> bool:
        return not self.allow_cross_instance

    def get_env_state(self, i: int) -> dict[str, Any]:
        """Emulator i's full state: the ALE state with its RNG, the frame stack, the max-pool
        buffer, lives, the no-op RNG and the episode log (in-process objects: not for files)."""
        stack = self.envs[i]
        pre = stack.env
        u = stack.unwrapped
        return {
            "instance": self.tokens[i],
            "ale": u.ale.cloneState(include_rng=True),
            "np_random": u.np_random.bit_generator.state,
            "queue": [np.array(x, copy=True) for x in stack.obs_queue],
            "obs_buffer": [np.array(x, copy=True) for x in pre.obs_buffer],
            "lives": pre.lives,
            "game_over": pre.game_over,
            "obs": self.obs[i].copy(),
            "episode": int(self.log.episode[i]),
            "actions": np.asarray(self.log.actions[i], np.uint8),
        }

    def set_env_state(self, i: int, s: dict[str, Any]) -> None:
        if s["instance"] != self.tokens[i]:
            if not self.allow_cross_instance:
                raise EnvError(
                    f"{self.env_id}: an emulator state restores only into the instance it was "
                    f"cloned from (got one of instance {s['instance']} for copy {i}, instance "
                    f"{self.tokens[i]}): in ale-py 0.12.1 cross-instance restores diverged in "
                    "about 2-3% of Q*bert and Tetris snapshots; pass allow_cross_instance=True "
                    "to accept that"
                )
            _warn_cross_instance(self.env_id)
        stack = self.envs[i]
        pre = stack.env
        u = stack.unwrapped
        u.ale.restoreState(s["ale"])
        u.np_random.bit_generator.state = s["np_random"]
        stack.obs_queue.clear()
        stack.obs_queue.extend(np.array(x, copy=True) for x in s["queue"])
        for buf, x in zip(pre.obs_buffer, s["obs_buffer"], strict=True):
            buf[...] = x
        pre.lives = s["lives"]
        pre.game_over = s["game_over"]
        self.obs[i] = s["obs"]
        self.log.episode[i] = s["episode"]
        self.log.actions[i] = s["actions"].astype(int).tolist()

    # -- resume: replay from the seeded reset ---------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        return {"log": self.log.state(), "obs": self.obs.copy()}

    def set_state(self, state: dict[str, Any]) -> None:
        self.log.load(state["log"])
        for i in range(self.num_envs):
            logged = list(self.log.actions[i])
            o = self._reset_one(i)
            for a in logged:
                o, *_ = self._step_one(i, a)
            self.obs[i] = o
        check_replay(self.env_id, self.obs, state["obs"])

    def close(self) -> None:
        for e in self.envs:
            e.close()


_warned: list[str] = []


def _warn_cross_instance(env_id: str) -> None:
    if env_id not in _warned:
        _warned.append(env_id)
        sys.stderr.write(
            f"optexp: warning: {env_id}: restoring emulator states into other instances "
            "(allow_cross_instance): ale-py 0.12.1 diverged in about 2-3% of such restores on "
            "Q*bert and Tetris\n"
        )


def _supports(env_id: str) -> str | None:
    return None if is_atari_id(env_id) else "it runs only ALE/<Game>-v5 ids"


@register_backend("ale_clone", supports=_supports, auto=is_atari_id, priority=50, restorable=True)
def make_ale_clone(env_id: str, num_envs: int, opts: dict[str, Any]) -> AtariCloneVecEnv:
    """One restorable emulator per copy (vine)."""
    opts = dict(opts)
    cross = bool(opts.pop("allow_cross_instance", False))
    return AtariCloneVecEnv(
        env_id=env_id,
        num_envs=num_envs,
        opts=AtariOptions.from_opts(env_id, opts),
        allow_cross_instance=cross,
    )
