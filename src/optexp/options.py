"""Options: the constraint types and the field helper every component's options use (a leaf).

Each component declares its options as a keyword-only dataclass beside its code (TRPO's in
:mod:`optexp.algos.trpo`, the single-path sampler's in :mod:`optexp.sampling.gae`, ...), each field
made with :func:`option`: its help text, its constraint (an :class:`Int`, :class:`Real`,
:class:`Choice`, ...) and whether it is ``shared`` by several components (γ) or ``resumable``
(may change when a run is resumed: it does not change what the next iteration computes). The
run's config (:mod:`optexp.config`) is assembled from the selected components' options; a flag,
a file key and a Python keyword are all generated from these fields.

A constraint converts a flag, file or keyword value to the field's type and rejects NaN, ±inf
and out-of-range values with one line naming the value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

from optexp.errors import ConfigError

__all__ = [
    "Choice",
    "Constraint",
    "Flag",
    "Int",
    "JsonObject",
    "Real",
    "Sizes",
    "Text",
    "constraint_of",
    "option",
    "option_fields",
]


def _fmt_num(x: float) -> str:
    if isinstance(x, int) and abs(x) >= 10_000:
        return f"{x:_}".replace("_", ",")
    return repr(x)


@dataclass(frozen=True, kw_only=True)
class Int:
    """An integer in ``[lo, hi]``; ``"1e6"`` and ``2.0`` are accepted, ``2.5`` and ``True`` not;
    ``optional`` also allows ``None`` (off)."""

    lo: int = 1
    hi: int = 10**9
    optional: bool = False

    def describe(self) -> str:
        return f"an integer in [{_fmt_num(self.lo)}, {_fmt_num(self.hi)}]"

    def metavar(self) -> str:
        return "INT"

    def coerce(self, name: str, v: Any) -> int | None:
        if self.optional and (v is None or (isinstance(v, str) and v.lower() in ("none", "off"))):
            return None
        x: Any = v
        if isinstance(x, str):
            s = x.strip()
            try:
                x = int(s)
            except ValueError:
                try:
                    x = float(s)
                except ValueError:
                    raise ConfigError(f"{name} must be {self.describe()}, got {v!r}") from None
        if isinstance(x, float):
            if not (math.isfinite(x) and x.is_integer() and abs(x) < 2**63):
                raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
            x = int(x)
        if not isinstance(x, int) or isinstance(x, bool):
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        if not self.lo <= x <= self.hi:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        return x


@dataclass(frozen=True, kw_only=True)
class Real:
    """A finite number in an interval; ``optional`` also allows ``None`` (off)."""

    lo: float = -math.inf
    hi: float = math.inf
    lo_open: bool = False
    hi_open: bool = False
    optional: bool = False

    def describe(self) -> str:
        if self.lo == -math.inf and self.hi == math.inf:
            return "a finite number"
        if self.hi == math.inf:
            return f"a finite number {'>' if self.lo_open else '>='} {self.lo:g}"
        if self.lo == -math.inf:
            return f"a finite number {'<' if self.hi_open else '<='} {self.hi:g}"
        left, right = "(" if self.lo_open else "[", ")" if self.hi_open else "]"
        return f"a number in {left}{self.lo:g}, {self.hi:g}{right}"

    def metavar(self) -> str:
        return "FLOAT"

    def coerce(self, name: str, v: Any) -> float | None:
        if self.optional and (v is None or (isinstance(v, str) and v.lower() in ("none", "off"))):
            return None
        x: Any = v
        if isinstance(x, str):
            try:
                x = float(x.strip())
            except ValueError:
                raise ConfigError(f"{name} must be {self.describe()}, got {v!r}") from None
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        x = float(x)
        ok = math.isfinite(x)
        ok = ok and (x > self.lo if self.lo_open else x >= self.lo)
        ok = ok and (x < self.hi if self.hi_open else x <= self.hi)
        if not ok:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        return x


@dataclass(frozen=True, kw_only=True)
class Choice:
    """One of a fixed set of strings (``options`` may be a callable, resolved when checked)."""

    options: Sequence[str] | Callable[[], Sequence[str]]
    what: str = ""

    def choices(self) -> tuple[str, ...]:
        opts = self.options() if callable(self.options) else self.options
        return tuple(opts)

    def describe(self) -> str:
        return "one of " + ", ".join(self.choices())

    def metavar(self) -> str:
        return "{" + ",".join(self.choices()) + "}"

    def coerce(self, name: str, v: Any) -> str:
        if not isinstance(v, str) or v not in self.choices():
            raise ConfigError(
                f"unknown {self.what or name} {v!r}: use one of {', '.join(self.choices())}"
            )
        return v


@dataclass(frozen=True, kw_only=True)
class Flag:
    """A boolean (``true/false/1/0/yes/no`` as text)."""

    def describe(self) -> str:
        return "true or false"

    def metavar(self) -> str:
        return "BOOL"

    def coerce(self, name: str, v: Any) -> bool:
        if isinstance(v, bool):
            return v
        if isinstance(v, str) and v.lower() in ("true", "false", "1", "0", "yes", "no"):
            return v.lower() in ("true", "1", "yes")
        raise ConfigError(f"{name} must be true or false, got {v!r}")


@dataclass(frozen=True, kw_only=True)
class Sizes:
    """A list of layer widths, each in ``[1, hi]``, at most ``max_len`` of them."""

    hi: int = 65_536
    max_len: int = 16

    def describe(self) -> str:
        return f"a list of at most {self.max_len} integers in [1, {self.hi}]"

    def metavar(self) -> str:
        return "N"

    def coerce(self, name: str, v: Any) -> tuple[int, ...]:
        items: Any = v
        if isinstance(items, str):
            items = [s for s in items.replace(",", " ").split() if s]
        if not isinstance(items, list | tuple) or len(items) > self.max_len:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        one = Int(lo=1, hi=self.hi)
        try:
            # Int(optional=False) never returns None
            return tuple(cast(int, one.coerce(name, s)) for s in items)
        except ConfigError:
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}") from None


@dataclass(frozen=True, kw_only=True)
class Text:
    """Any string."""

    def describe(self) -> str:
        return "a string"

    def metavar(self) -> str:
        return "STR"

    def coerce(self, name: str, v: Any) -> str:
        if not isinstance(v, str):
            raise ConfigError(f"{name} must be a string, got {v!r}")
        if "\x00" in v:
            raise ConfigError(f"{name} must not contain NUL characters")
        return v


@dataclass(frozen=True, kw_only=True)
class JsonObject:
    """A JSON object (dict of keyword arguments); given as JSON text on the command line."""

    def describe(self) -> str:
        return "a JSON object such as '{\"max_steps\": 500}'"

    def metavar(self) -> str:
        return "JSON"

    def coerce(self, name: str, v: Any) -> dict[str, Any]:
        x = v
        if isinstance(x, str):
            try:
                x = json.loads(x) if x.strip() else {}
            except json.JSONDecodeError as e:
                raise ConfigError(f"{name} must be {self.describe()}: {e.msg} in {v!r}") from None
        if not isinstance(x, dict):
            raise ConfigError(f"{name} must be {self.describe()}, got {v!r}")
        try:
            json.dumps(x, allow_nan=False)
        except (TypeError, ValueError):
            raise ConfigError(f"{name} must hold only finite JSON values, got {v!r}") from None
        return dict(x)


Constraint = Any  # Int | Real | Choice | Flag | Sizes | Text | JsonObject, or any object with
# describe() / metavar() / coerce(name, value) (the environment id's lives in optexp.envs.options)


def option(
    text: str,
    *,
    check: Any = None,
    shared: bool = False,
    resumable: bool = False,
    **kw: Any,
) -> Any:
    """A dataclass field with its help text and constraint.

    Args:
        text: the help text (CLI ``--help``, ``optexp presets``, docs).
        check: the constraint; None derives one from the default's type.
        shared: declared by several components (e.g. γ, read by every sampler).
        resumable: may change on ``--resume`` (it does not change what the next iteration
            computes, e.g. ``iters``, ``progress``).
    """
    meta = {"help": text, "check": check, "shared": shared, "resumable": resumable}
    return field(metadata=meta, **kw)


def option_fields(cls: type) -> tuple[dataclasses.Field[Any], ...]:
    """The option fields of an options dataclass (those made with :func:`option`)."""
    return tuple(f for f in dataclasses.fields(cls) if "help" in f.metadata)


def field_default(f: dataclasses.Field[Any]) -> Any:
    """A field's default value (a fresh one for ``default_factory`` fields)."""
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return f.default


@dataclass(frozen=True, kw_only=True)
class _ByType:
    """The fallback for a field that declares no constraint: its default's type, finite."""

    kind: type

    def describe(self) -> str:
        return f"a {self.kind.__name__}"

    def metavar(self) -> str:
        return self.kind.__name__.upper()

    def coerce(self, name: str, v: Any) -> Any:
        if self.kind is bool:
            return Flag().coerce(name, v)
        if self.kind is int:
            return Int(lo=-(2**62), hi=2**62).coerce(name, v)
        if self.kind is float:
            return Real().coerce(name, v)
        if self.kind is tuple:
            return Sizes().coerce(name, v)
        if not isinstance(v, self.kind):
            raise ConfigError(f"{name} must be of type {self.kind.__name__}, got {v!r}")
        return v


def constraint_of(f: dataclasses.Field[Any]) -> Any:
    """The constraint of field ``f`` (declared, or derived from its default's type)."""
    check = f.metadata.get("check")
    return check if check is not None else _ByType(kind=type(field_default(f)))
