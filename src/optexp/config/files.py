"""Config files: TOML/JSON loading and the named preset files (``--config NAME``)."""

from __future__ import annotations

import json
import tomllib
from pathlib import Path
from typing import Any

from optexp.errors import ConfigError

PRESET_DIR = Path(__file__).parent / "presets"
CONFIG_SUFFIXES = (".toml", ".json")


def named_presets() -> dict[str, tuple[Path, str]]:
    """Preset files ``config/presets/<name>.toml``: ``{name: (path, description)}``.

    The description is the file's first comment line.
    """
    out: dict[str, tuple[Path, str]] = {}
    if PRESET_DIR.is_dir():
        for p in sorted(PRESET_DIR.glob("*.toml")):
            desc = ""
            for line in p.read_text(errors="replace").splitlines():
                if line.strip().startswith("#"):
                    desc = line.strip().lstrip("#").strip()
                    break
            out[p.stem] = (p, desc)
    return out


def resolve_config_file(name: str | Path) -> Path:
    """An existing path, or the file of a named preset; else one-line :class:`ConfigError`."""
    p = Path(name)
    if p.exists():
        return p
    presets = named_presets()
    if str(name) in presets:
        return presets[str(name)][0]
    names = ", ".join(presets) or "none"
    raise ConfigError(
        f"config file {str(name)!r} does not exist and is not a preset name (presets: {names}; "
        "see optexp presets)"
    )


def load_config_file(path: str | Path) -> dict[str, Any]:
    """Read a TOML or JSON file of config keys (or a named preset)."""
    p = resolve_config_file(path)
    if p.is_dir():
        raise ConfigError(f"config file {str(p)!r} is a folder, not a .toml or .json file")
    if p.suffix.lower() not in CONFIG_SUFFIXES:
        raise ConfigError(
            f"config file {str(p)!r} has an unsupported extension {p.suffix or '(none)'!r}: "
            "optexp reads .toml and .json"
        )
    try:
        text = p.read_bytes().decode("utf-8")
    except OSError as e:
        raise ConfigError(f"cannot read config file {str(p)!r}: {e.strerror}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"config file {str(p)!r} is not UTF-8 text (binary content?)") from None
    if "\x00" in text:
        raise ConfigError(f"config file {str(p)!r} is not text (it contains NUL bytes)")
    try:
        data = tomllib.loads(text) if p.suffix.lower() == ".toml" else json.loads(text)
    except json.JSONDecodeError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid JSON: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {str(p)!r} is not valid TOML: {e}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config file {str(p)!r} must hold a table of keys")
    return data
