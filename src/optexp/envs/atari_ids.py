"""Atari ids: ``ALE/<Game>-v5``, short game names (``pong``, ``space_invaders``), ROM names and
the registration of ale-py's ids with Gymnasium (:mod:`optexp.envs.atari`)."""

from __future__ import annotations

import re

import gymnasium as gym

from optexp.errors import EnvError

# Table 1's seven games (Mnih et al. 2013), by their ALE id names
TABLE1_GAMES: tuple[str, ...] = (
    "BeamRider",
    "Breakout",
    "Enduro",
    "Pong",
    "Qbert",
    "Seaquest",
    "SpaceInvaders",
)
_ID = re.compile(r"^ALE/([A-Za-z0-9]+)-v5$")
_registered: list[bool] = []


def register_ids() -> None:
    """Import ale_py and register its ``ALE/...`` ids with Gymnasium (once)."""
    if _registered:
        return
    try:
        import ale_py
    except ImportError:
        raise EnvError("Atari environments need ale-py: pip install 'optexp[atari]'") from None
    gym.register_envs(ale_py)
    _registered.append(True)


def is_atari_id(env_id: str) -> bool:
    """Whether ``env_id`` is an ``ALE/<Game>-v5`` id."""
    return _ID.match(env_id) is not None


def resolve_alias(name: str) -> str | None:
    """``ALE/<Game>-v5`` for an ALE id or a short game name (``pong``, ``Pong``,
    ``space_invaders``, ``SpaceInvaders``; case and underscores ignored), else None. Registers
    the ALE ids when it answers."""
    if not isinstance(name, str) or "/" in name.replace("ALE/", "", 1) or ":" in name:
        return None
    if is_atari_id(name):
        register_ids()
        return name if name in gym.registry else None
    key = name.replace("_", "").lower()
    if not key.isalnum():
        return None
    try:
        from ale_py import roms
    except ImportError:
        return None
    if key not in {r.replace("_", "") for r in roms.get_all_rom_ids()}:
        return None
    register_ids()
    for env_id in gym.registry:
        m = _ID.match(env_id)
        if m and m.group(1).lower() == key:
            return env_id
    return None


def game_of(env_id: str) -> str:
    """``ALE/Pong-v5`` -> ``Pong``."""
    m = _ID.match(env_id)
    if m is None:
        raise EnvError(f"{env_id!r} is not an Atari id: use ALE/<Game>-v5 or a game name")
    return m.group(1)


def rom_of(env_id: str) -> str:
    """The ROM name ale_py uses: ``ALE/SpaceInvaders-v5`` -> ``space_invaders``."""
    return re.sub(r"(?<!^)(?=[A-Z])", "_", game_of(env_id)).lower()
