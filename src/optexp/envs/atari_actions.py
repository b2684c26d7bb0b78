"""The factored action space of thesis sec. 3.13: (horizontal, vertical, fire) on ALE's full
18-action set, reduced to the factors and values a game's minimal action set uses
(:mod:`optexp.envs.atari`)."""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from optexp.envs.atari_ids import rom_of
from optexp.errors import EnvError

FACTOR_NAMES: tuple[str, ...] = ("horizontal", "vertical", "fire")
FULL_VALUES: tuple[tuple[int, ...], ...] = ((-1, 0, 1), (-1, 0, 1), (0, 1))


@dataclass(frozen=True, kw_only=True)
class FactoredActions:
    """The reduced product of the (horizontal, vertical, fire) factors for one game.

    Attributes:
        names: the factors kept, e.g. ``("horizontal", "fire")`` for Pong.
        values: per kept factor its values, in index order (horizontal: −1 left, 0, +1 right;
            vertical: −1 down, 0, +1 up; fire: 0, 1).
        table: ``[Π sizes]`` int32, the index into ALE's full action set of each factored
            action (row-major over the factors).
    """

    names: tuple[str, ...]
    values: tuple[tuple[int, ...], ...]
    table: np.ndarray

    @property
    def sizes(self) -> tuple[int, ...]:
        return tuple(len(v) for v in self.values)

    def to_ale(self, actions: np.ndarray) -> np.ndarray:
        """``[N, n_factors]`` factor indices -> ``[N]`` int32 indices into the full set."""
        a = np.asarray(actions)
        if a.ndim != 2 or a.shape[1] != len(self.sizes):
            raise EnvError(
                f"Atari actions must be [N, {len(self.sizes)}] factor indices "
                f"({', '.join(self.names)}), got shape {a.shape}"
            )
        flat = np.ravel_multi_index(tuple(a.T.astype(np.int64)), self.sizes, mode="clip")
        return self.table[flat]

    @classmethod
    def for_game(cls, env_id: str, *, factored: bool = True) -> FactoredActions:
        """The reduced product over the game's minimal action set (``factored=False``: one
        factor, ALE's 18 actions)."""
        from ale_py import Action, AtariEnv

        full: list[Any] = list(Action)  # type: ignore[call-overload]  # the 18 actions, in id order
        if not factored:
            return cls(
                names=("action",),
                values=(tuple(range(len(full))),),
                table=np.arange(len(full), dtype=np.int32),
            )
        minimal = _minimal_action_set(env_id)
        triple = {
            AtariEnv.map_action_idx(h, v, bool(f)): (h, v, f)
            for h, v, f in itertools.product(*FULL_VALUES)
        }
        used = [sorted({triple[a][j] for a in minimal}) for j in range(3)]
        keep = [j for j in range(3) if len(used[j]) > 1]
        if not keep:
            raise EnvError(f"{env_id}'s minimal action set {minimal} has no factor that varies")
        values = tuple(tuple(used[j]) for j in keep)
        table = np.empty(int(np.prod([len(v) for v in values])), np.int32)
        for flat, combo in enumerate(itertools.product(*values)):
            hvf = [0, 0, 0]
            for j, x in zip(keep, combo, strict=True):
                hvf[j] = x
            table[flat] = full.index(AtariEnv.map_action_idx(hvf[0], hvf[1], bool(hvf[2])))
        return cls(names=tuple(FACTOR_NAMES[j] for j in keep), values=values, table=table)

    def space(self) -> gym.Space:
        if len(self.sizes) == 1:
            return gym.spaces.MultiDiscrete([self.sizes[0]])
        return gym.spaces.MultiDiscrete(list(self.sizes))


_MINIMAL: dict[str, list[Any]] = {}


def _minimal_action_set(env_id: str) -> list[Any]:
    if env_id not in _MINIMAL:
        from ale_py import ALEInterface, LoggerMode, roms

        ALEInterface.setLoggerMode(LoggerMode.Error)
        ale = ALEInterface()
        ale.loadROM(str(roms.get_rom_path(rom_of(env_id))))
        _MINIMAL[env_id] = list(ale.getMinimalActionSet())
    return _MINIMAL[env_id]
