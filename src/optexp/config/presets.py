"""Per-environment presets as data (``config/defaults.toml``), keyed by (algorithm, environment
id or family); the reasons for each value are in docs/tuning.md, not in code."""

from __future__ import annotations

import fnmatch
import tomllib
from functools import cache
from pathlib import Path
from typing import Any

from optexp.errors import ConfigError

DEFAULTS_FILE = Path(__file__).parent / "defaults.toml"
THESIS_3D_NETWORK: tuple[int, ...] = (100, 50, 25)


def _tuples(values: dict[str, Any]) -> dict[str, Any]:
    return {k: tuple(v) if isinstance(v, list) else v for k, v in values.items()}


@cache
def _data() -> dict[str, Any]:
    try:
        return tomllib.loads(DEFAULTS_FILE.read_text())
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"cannot read the presets file {str(DEFAULTS_FILE)!r}: {e}") from None


def families() -> dict[str, tuple[str, ...]]:
    """Family name -> the ids (or fnmatch patterns) in it."""
    return {k: tuple(v) for k, v in _data().get("families", {}).items()}


def family_of(env_id: str) -> str | None:
    """The family an id belongs to, if any."""
    for name, ids in families().items():
        if any(fnmatch.fnmatchcase(env_id, pat) for pat in ids):
            return name
    return None


def generic_preset() -> dict[str, Any]:
    """What an id without a preset of its own gets."""
    return _tuples(_data().get("generic", {}))


def _matches(entry: dict[str, Any], env_id: str, algo: str | None) -> str | None:
    """``"family"`` / ``"env"`` if ``entry`` applies to (env_id, algo), else None."""
    a = entry.get("algo", "*")
    if algo is not None and a != "*" and a != algo:
        return None
    if algo is None and a != "*":
        return None
    if "family" in entry and family_of(env_id) == entry["family"]:
        return "family"
    if env_id in entry.get("env", ()):
        return "env"
    return None


def preset_for(env_id: str, algo: str | None = None) -> dict[str, Any]:
    """The preset of (``algo``, ``env_id``): its family's entries, then its own, in file order
    (``GENERIC`` for an id that no entry names). Aliases must be resolved by the caller."""
    entries = _data().get("preset", [])
    hits = [(kind, e) for e in entries if (kind := _matches(e, env_id, algo)) is not None]
    if not hits and not any(_matches(e, env_id, None) for e in entries):
        return generic_preset()
    out: dict[str, Any] = {}
    for want in ("family", "env"):
        for kind, e in hits:
            if kind == want:
                out.update(_tuples(e.get("values", {})))
    return out


def preset_source(env_id: str) -> str:
    """Which preset an id gets, in words (``optexp presets``)."""
    entries = _data().get("preset", [])
    kinds = {k for e in entries if (k := _matches(e, env_id, None))}
    fam = family_of(env_id)
    if "env" in kinds and fam:
        return f"its own preset over the {fam} family's"
    if "env" in kinds:
        return "its own preset"
    if fam:
        return f"the {fam} family's shared preset"
    return "the generic preset"


def algo_additions(env_id: str) -> dict[str, dict[str, Any]]:
    """Algorithm -> what the entries limited to it add for ``env_id`` over :func:`preset_for`'s
    values (``optexp presets``: MuJoCo's TRPO-only trust-region units)."""
    out: dict[str, dict[str, Any]] = {}
    for want in ("family", "env"):
        for e in _data().get("preset", []):
            a = e.get("algo", "*")
            if a != "*" and _matches(e, env_id, a) == want:
                out.setdefault(a, {}).update(_tuples(e.get("values", {})))
    return out


def all_presets() -> dict[str, dict[str, Any]]:
    """Every id named by an entry or a family -> its preset (for ``optexp presets``)."""
    ids: list[str] = []
    for e in _data().get("preset", []):
        ids += [i for i in e.get("env", ()) if i not in ids]
    for members in families().values():
        ids += [i for i in members if i not in ids and "*" not in i]
    return {i: preset_for(i) for i in ids}
