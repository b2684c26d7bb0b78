"""Atari from pixels (thesis sec. 3.8.2, 3.13, Tables 1 and 3): ``ALE/<Game>-v5`` behind
:class:`~optexp.envs.base.VecEnv`, with the Mnih et al. (2013) preprocessing and the factored
action space of sec. 3.13.

Two backends (:mod:`optexp.envs.backends`):

* ``ale`` — ``ale_py.vector_env.AtariVectorEnv``: the emulators and the preprocessing run on
  C++ threads (``threads``, default 2). Single path sampling uses it (``--vec-env auto``).
* ``ale_clone`` — one Gymnasium ``AtariEnv`` per copy with ``AtariPreprocessing`` +
  ``FrameStackObservation``: each emulator saves and restores its own state
  (``ALEInterface.cloneState(include_rng=True)`` together with the frame stack and the
  max-pool buffer), which vine sampling needs. ``--vec-env auto`` picks it for vine.

Conventions where the thesis is silent (each is an ``--env-kwargs`` key, see
:class:`AtariOptions`): grayscale 84×84 (ALE's resize of the whole screen, not 2013's crop of a
110×84 image), a stack of 4, frame skip 4 with the max over the last two frames, up to 30 no-op
actions at the start of each episode, a life loss is *not* terminal (the thesis notes no
penalty is incurred when a life is lost), rewards clipped to their sign for learning while
episode returns report the game score, sticky actions off, no FIRE at reset, and episodes cut at
108,000 frames. One environment step is one *agent* step (4 frames): ``env_steps``, Table 3's
"simulator steps" and ``--total-steps`` all count agent steps.

Actions: the thesis's triple (horizontal ∈ {left, no-op, right}, vertical ∈ {up, no-op, down},
fire ∈ {no, yes}) on ALE's full 18-action set via ``AtariEnv.map_action_idx(h, v, fire)``. A
factor whose value never varies over the game's minimal action set is dropped and a factor keeps
only the values the minimal set uses (the reduced product): Pong gets 3 × 2 = 6 actions, Q*bert
3 × 3 × 2. The policy is a :class:`~optexp.core.distributions.FactoredCategorical` over them.
(Ids and game names: :mod:`optexp.envs.atari_ids`; the factored actions:
:mod:`optexp.envs.atari_actions`; the restorable backend: :mod:`optexp.envs.atari_clone`; this
module: the options, the action log and the threaded backend.)

Resume: neither backend serializes emulator states across processes (restoring an ALE state
into a different emulator instance diverged on Q*bert and Tetris in ale-py 0.12.1). Instead each
episode starts from a reset with a seed derived from ``(seed, copy, episode number)``, the
actions since are logged, and :meth:`set_state` replays them; the replayed observation is
checked against the saved one.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from optexp.envs.atari_actions import FactoredActions
from optexp.envs.atari_ids import (
    is_atari_id,
    register_ids,
    rom_of,
)
from optexp.envs.backends import register_backend
from optexp.envs.base import StepResult
from optexp.errors import EnvError

# ---------------------------------------------------------------------------------------------
# Options


@dataclass(frozen=True, kw_only=True)
class AtariOptions:
    """The preprocessing, each part a flag (``--env-kwargs '{"noop_max": 0}'``).

    Attributes:
        frameskip: emulator frames per agent step (Mnih: 4).
        maxpool: pixel-wise max over the last two frames of a step (``ale`` only may turn it off).
        stack: frames in an observation (Mnih: 4).
        size: the square frame side after resizing (84).
        noop_max: at most this many no-op steps at the start of an episode (0: none).
        episodic_life: a life loss ends the episode (``terminated``).
        clip_rewards: rewards for learning are sign(r); episode returns stay the game score.
        sticky: ALE's repeat-action probability (0: deterministic given the actions).
        fire_reset: press FIRE at reset (``ale`` only).
        factored: the factored action space of sec. 3.13 (False: ALE's 18 actions, Discrete).
        max_frames: episodes are truncated after this many frames.
        threads: C++ threads of the ``ale`` backend.
        halves: the ``ale`` backend steps its copies as two halves, each on half the threads,
            so that a sampler can infer for one half while the other emulates (for machines
            with a core to spare beyond ``threads``; on 2 busy cores it measured slower).
    """

    frameskip: int = 4
    maxpool: bool = True
    stack: int = 4
    size: int = 84
    noop_max: int = 30
    episodic_life: bool = False
    clip_rewards: bool = True
    sticky: float = 0.0
    fire_reset: bool = False
    factored: bool = True
    max_frames: int = 108_000
    threads: int = 2
    halves: bool = False

    @classmethod
    def from_opts(cls, env_id: str, opts: dict[str, Any]) -> AtariOptions:
        names = {f.name: f for f in fields(cls)}
        bad = [k for k in opts if k not in names]
        if bad:
            raise EnvError(f"unknown Atari option {bad[0]!r} for {env_id}: use {', '.join(names)}")
        out: dict[str, Any] = {}
        for k, v in opts.items():
            kind: type[Any] = type(names[k].default)  # bool, int or float (every field has one)
            if kind is bool and not isinstance(v, bool):
                raise EnvError(f"Atari option {k} must be true or false, got {v!r}")
            if kind is int and (isinstance(v, bool) or not isinstance(v, int)):
                raise EnvError(f"Atari option {k} must be an integer, got {v!r}")
            if kind is float and (isinstance(v, bool) or not isinstance(v, int | float)):
                raise EnvError(f"Atari option {k} must be a number, got {v!r}")
            out[k] = kind(v)
        o = cls(**out)
        for k, lo in (("frameskip", 1), ("stack", 1), ("size", 8), ("max_frames", 1)):
            if getattr(o, k) < lo:
                raise EnvError(f"Atari option {k} must be >= {lo}, got {getattr(o, k)}")
        if o.noop_max < 0 or o.threads < 0:
            raise EnvError(f"Atari options noop_max and threads must be >= 0, got {o}")
        if not 0.0 <= o.sticky <= 1.0:
            raise EnvError(f"Atari option sticky must be in [0, 1], got {o.sticky}")
        return o


# ---------------------------------------------------------------------------------------------
# Episode seeds and the action log (replayed on resume)


def episode_seed(base: int, copy: int, episode: int) -> int:
    """The reset seed of episode ``episode`` of copy ``copy`` (a SeedSequence hash)."""
    return int(np.random.SeedSequence([base, copy, episode]).generate_state(1)[0] & 0x7FFFFFFF)


class EpisodeLog:
    """Per copy: the episode number and the ALE actions taken since its reset."""

    def __init__(self, *, n: int, base: int) -> None:
        self.base = base
        self.episode = np.zeros(n, np.int64)
        self.actions: list[list[int]] = [[] for _ in range(n)]

    def seed(self, i: int) -> int:
        return episode_seed(self.base, i, int(self.episode[i]))

    def state(self) -> dict[str, Any]:
        return {
            "base": self.base,
            "episode": self.episode.copy(),
            "actions": [np.asarray(a, np.uint8) for a in self.actions],
        }

    def load(self, s: dict[str, Any]) -> None:
        self.base = int(s["base"])
        self.episode = np.array(s["episode"], np.int64)
        self.actions = [np.asarray(a).astype(int).tolist() for a in s["actions"]]


def clip_rewards(rewards: np.ndarray, on: bool) -> np.ndarray:
    return np.sign(rewards) if on else rewards  # Mnih et al. 2013: rewards clipped to ±1


# ---------------------------------------------------------------------------------------------
# The threaded backend (single path)


class AtariVecEnv:
    """``AtariVectorEnv`` (C++ threads, preprocessing built in) behind :class:`VecEnv`.

    Observations ``[N, stack, size, size]`` uint8; actions ``[N, n_factors]`` (factored) int64.

    With ``halves`` the copies are two ``AtariVectorEnv`` instances (the first
    ⌈N/2⌉ copies and the rest), each on half of the ``threads``: :meth:`send_part` and
    :meth:`recv_part` step one half while the caller works on the other (the single-path
    sampler infers the actions of one half while the other emulates). :meth:`step` steps both
    halves at once. Each copy's episodes depend only on its own seeds and actions, so the split
    changes no trajectory.
    """

    def __init__(self, *, env_id: str, num_envs: int, opts: AtariOptions) -> None:
        from ale_py.vector_env import AtariVectorEnv

        self.env_id = env_id
        self.opts = opts
        self.num_envs = num_envs
        self.actions = FactoredActions.for_game(env_id, factored=opts.factored)
        halves = opts.halves and num_envs >= 2 and opts.threads != 1
        sizes = [-(-num_envs // 2), num_envs // 2] if halves else [num_envs]
        threads = (
            [opts.threads // 2, opts.threads - opts.threads // 2] if halves else [opts.threads]
        )
        self.parts: list[slice] = []
        self.envs: list[Any] = []
        lo = 0
        for size, thr in zip(sizes, threads, strict=True):
            self.parts.append(slice(lo, lo + size))
            lo += size
            self.envs.append(
                AtariVectorEnv(
                    rom_of(env_id),
                    size,
                    num_threads=thr,
                    autoreset_mode="SameStep",
                    full_action_space=True,
                    repeat_action_probability=opts.sticky,
                    img_height=opts.size,
                    img_width=opts.size,
                    stack_num=opts.stack,
                    frameskip=opts.frameskip,
                    maxpool=opts.maxpool,
                    noop_max=opts.noop_max,
                    episodic_life=opts.episodic_life,
                    reward_clipping=False,
                    use_fire_reset=opts.fire_reset,
                    max_num_frames_per_episode=opts.max_frames,
                )
            )
        self.single_observation_space = self.envs[0].single_observation_space
        self.single_action_space = self.actions.space()
        self.frame_stack = opts.stack  # observations stack the last S frames, oldest first
        self.log = EpisodeLog(n=num_envs, base=0)
        self.obs = np.zeros((num_envs, *self.single_observation_space.shape), np.uint8)
        self._order = [np.arange(size) for size in sizes]
        self._sent: list[np.ndarray | None] = [None] * len(self.parts)

    # -- the halves --------------------------------------------------------------------------
    def _reset_rows(self, p: int, mask: np.ndarray) -> np.ndarray:
        """Seeded reset of part ``p``'s copies where ``mask`` (over the part's rows)."""
        rows = self.parts[p]
        idx = np.flatnonzero(mask) + rows.start
        seeds = np.array([self.log.seed(int(i)) for i in idx], np.int64)
        if mask.all():
            obs, _ = self.envs[p].reset(seed=seeds)
        else:
            obs, _ = self.envs[p].reset(seed=seeds, options={"reset_mask": mask})
        for i in idx:
            self.log.actions[int(i)] = []
        return obs

    def _raw_recv(self, p: int) -> tuple[Any, ...]:
        obs, rew, term, trunc, info = self.envs[p].recv()
        if not np.array_equal(info["env_id"], self._order[p]):
            raise EnvError(f"AtariVectorEnv returned environments {info['env_id']} out of order")
        return obs, rew, term, trunc, info

    def send_part(self, p: int, actions: np.ndarray) -> None:
        """Start stepping part ``p`` (rows :attr:`parts` ``[p]``) with ``actions [m, k]``."""
        if self._sent[p] is not None:
            raise EnvError(f"part {p} of {self.env_id} was sent actions twice without recv_part")
        ids = self.actions.to_ale(actions)
        self.envs[p].send(ids.astype(np.int32))
        self._sent[p] = ids

    def recv_part(self, p: int) -> StepResult:
        """Wait for part ``p``'s step; its rows of a :class:`StepResult`."""
        ids = self._sent[p]
        if ids is None:
            raise EnvError(f"part {p} of {self.env_id} has no step in flight: send_part first")
        self._sent[p] = None
        rows = self.parts[p]
        obs, rew, term, trunc, info = self._raw_recv(p)
        for j, i in enumerate(range(rows.start, rows.stop)):
            self.log.actions[i].append(int(ids[j]))
        done = term | trunc
        final_obs = obs
        if done.any():
            final_obs = obs.copy()
            final_obs[done] = info["final_obs"][done]
            self.log.episode[rows.start + np.flatnonzero(done)] += 1
            obs = self._reset_rows(p, done)  # our seeded reset replaces ALE's own autoreset
        self.obs[rows] = obs
        score = np.asarray(rew, np.float64)
        return StepResult(
            obs,
            clip_rewards(score, self.opts.clip_rewards),
            np.asarray(term, bool),
            np.asarray(trunc & ~term, bool),
            final_obs,
            scores=score,
        )

    # -- VecEnv ------------------------------------------------------------------------------
    def reset(self, seed: int | None = None) -> np.ndarray:
        self.log = EpisodeLog(n=self.num_envs, base=0 if seed is None else int(seed))
        for p, rows in enumerate(self.parts):
            self.obs[rows] = self._reset_rows(p, np.ones(rows.stop - rows.start, bool))
        return self.obs.copy()

    def step(self, actions: np.ndarray) -> StepResult:
        a = np.asarray(actions)
        for p, rows in enumerate(self.parts):
            self.send_part(p, a[rows])
        res = [self.recv_part(p) for p in range(len(self.parts))]
        if len(res) == 1:
            return res[0]
        return StepResult(
            np.concatenate([r.obs for r in res]),
            np.concatenate([r.rewards for r in res]),
            np.concatenate([r.terminated for r in res]),
            np.concatenate([r.truncated for r in res]),
            np.concatenate([r.final_obs for r in res]),
            scores=np.concatenate([r.score for r in res]),
        )

    def get_state(self) -> dict[str, Any]:
        return {"log": self.log.state(), "obs": self.obs.copy()}

    def set_state(self, state: dict[str, Any]) -> None:
        """Replay every copy's current episode from its seeded reset (see the module doc)."""
        self.log.load(state["log"])
        lens = np.array([len(a) for a in self.log.actions])
        L = int(lens.max(initial=0))
        start = L - lens  # copy i is reset at vector step start[i], then replays its actions
        logged = [list(a) for a in self.log.actions]
        for p, rows in enumerate(self.parts):
            self.obs[rows] = self._reset_rows(p, np.ones(rows.stop - rows.start, bool))
        for s in range(L):
            fresh = (start == s) & (s > 0)
            for p, rows in enumerate(self.parts):
                if fresh[rows].any():
                    self.obs[rows] = self._reset_rows(p, fresh[rows])
            ids = np.array(
                [logged[i][s - start[i]] if s >= start[i] else 0 for i in range(self.num_envs)],
                np.int32,
            )
            for p, rows in enumerate(self.parts):
                self.envs[p].send(ids[rows])
            for p, rows in enumerate(self.parts):
                self.obs[rows] = self._raw_recv(p)[0]
        late = start == L
        if L > 0 and late.any():
            for p, rows in enumerate(self.parts):
                if late[rows].any():
                    self.obs[rows] = self._reset_rows(p, late[rows])
        self.log.actions = logged
        check_replay(self.env_id, self.obs, state["obs"])

    def close(self) -> None:
        for e in self.envs:
            e.close()


def check_replay(env_id: str, got: np.ndarray, want: np.ndarray) -> None:
    if not np.array_equal(got, np.asarray(want)):
        bad = [int(i) for i in range(len(got)) if not np.array_equal(got[i], want[i])]
        warnings.warn(
            f"{env_id}: replaying the episodes in progress did not reproduce the saved frames "
            f"of copies {bad}: the resumed run is not bit-for-bit identical",
            stacklevel=3,
        )


# ---------------------------------------------------------------------------------------------
# Backend registration


def _supports(env_id: str) -> str | None:
    return None if is_atari_id(env_id) else "it runs only ALE/<Game>-v5 ids"


@register_backend("ale", supports=_supports, auto=is_atari_id, priority=60, restorable=False)
def make_ale(env_id: str, num_envs: int, opts: dict[str, Any]) -> AtariVecEnv:
    """ALE's threaded vector env with the thesis's preprocessing (single path)."""
    register_ids()
    return AtariVecEnv(env_id=env_id, num_envs=num_envs, opts=AtariOptions.from_opts(env_id, opts))
