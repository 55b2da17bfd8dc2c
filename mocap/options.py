"""Option dataclasses that describe and check themselves.

A stage's settings are a frozen dataclass whose fields are made with
:func:`option`: a default, one line of help (units included) and the valid
range. :func:`validate` (called from the dataclass's ``__post_init__``)
checks every field once, when the options are built, and raises
:class:`OptionError` naming the field; the run config
(``studio.config.RunConfig``) is generated from these same dataclasses, so
its TOML keys, help comments and checks never drift from the library's.

>>> from dataclasses import dataclass
>>> @dataclass(frozen=True)
... class Demo:
...     tol_px: float = option(2.0, "tolerance, px", gt=0.0)
...     def __post_init__(self):
...         validate(self)
>>> Demo(tol_px=-1.0)
Traceback (most recent call last):
...
mocap.options.OptionError: tol_px must be greater than 0.0, got -1.0

Rules a field may carry: ``choices`` (allowed values), ``each_in`` (allowed
items of a list), ``ge`` / ``gt`` / ``le`` / ``lt`` (bounds of a number or of
each item of a list), ``min_len`` (of a list), ``increasing`` (a list's
items); ``config=False`` keeps a field out of run-config files (a value TOML cannot
hold, or one the run sets from elsewhere).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import types
import typing
from dataclasses import field
from typing import Any

from mocap.errors import MocapError

__all__ = ["OptionError", "convert", "help_text", "option", "option_type", "plain", "toml_value",
           "validate"]


class OptionError(MocapError):
    """An option's value is invalid; ``key`` names the option, the message says why."""

    def __init__(self, key: str, reason: str) -> None:
        super().__init__(f"{key} {reason}")
        self.key, self.reason = key, reason

    def under(self, prefix: str) -> "OptionError":
        """The same error with its key prefixed (``"triangulate."`` + ``"tol_px"``)."""
        return OptionError(f"{prefix}{self.key}", self.reason)


def option(default: Any, help: str, **rules: Any) -> Any:
    """A dataclass field with a default, one line of help (units included) and its rules."""
    if isinstance(default, (list, tuple)):
        value = tuple(default)
        return field(default_factory=lambda: value, metadata={"help": help, **rules})
    return field(default=default, metadata={"help": help, **rules})


def help_text(cls: type, name: str) -> str:
    """The help line of field ``name`` of option class ``cls``."""
    return {f.name: f for f in dataclasses.fields(cls)}[name].metadata.get("help", "")


@functools.lru_cache(maxsize=None)
def _hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints`` of a class, resolved once (it compiles every annotation string)."""
    return typing.get_type_hints(cls)


@functools.lru_cache(maxsize=None)
def _option_fields(cls: type) -> tuple:
    """The :func:`option` fields of a dataclass, with their resolved types."""
    hints = _hints(cls)
    return tuple((f.name, f.metadata, hints[f.name]) for f in dataclasses.fields(cls) if "help" in f.metadata)


def option_type(cls: type, name: str) -> Any:
    """The resolved type annotation of field ``name`` of ``cls``."""
    return _hints(cls)[name]


def validate(obj: Any) -> None:
    """Check every :func:`option` field of dataclass instance ``obj`` against its type and rules.

    Raises
    ------
    OptionError
        The first field that fails, named with its reason.
    """
    for name, metadata, tp in _option_fields(type(obj)):
        value = getattr(obj, name)
        if metadata.get("config", True):  # a field kept out of config files checks its own type
            convert(name, plain(value), tp)
        _check_rules(name, value, metadata)


def _check_rules(key: str, value: Any, m: dict) -> None:
    if value is None:
        return
    if "choices" in m and value not in m["choices"]:
        raise OptionError(key, f"must be one of {', '.join(map(repr, m['choices']))}, got {value!r}")
    if "each_in" in m:
        bad = [v for v in value if v not in m["each_in"]]
        if bad:
            raise OptionError(key, f"has {bad[0]!r}, which is not one of {', '.join(m['each_in'])}")
    items = value if isinstance(value, tuple) else (value,)
    for v in items:
        if isinstance(v, (str, bool, tuple)):
            continue
        if "ge" in m and not v >= m["ge"]:
            raise OptionError(key, f"must be at least {m['ge']}, got {value!r}")
        if "gt" in m and not v > m["gt"]:
            raise OptionError(key, f"must be greater than {m['gt']}, got {value!r}")
        if "le" in m and not v <= m["le"]:
            raise OptionError(key, f"must be at most {m['le']}, got {value!r}")
        if "lt" in m and not v < m["lt"]:
            raise OptionError(key, f"must be less than {m['lt']}, got {value!r}")
    if "min_len" in m and len(value) < m["min_len"]:
        raise OptionError(key, f"needs at least {m['min_len']} values, got {list(value)!r}")
    if m.get("increasing") and any(b <= a for a, b in zip(value, value[1:])):
        raise OptionError(key, f"must be increasing, got {list(value)!r}")


def _name(tp: Any, plural: bool = False) -> str:
    if typing.get_origin(tp) is tuple:
        return ("lists" if plural else "a list") + f" of {_name(typing.get_args(tp)[0], True)}"
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        text = " or ".join(_name(a, plural) for a in args)
        return text + (" (or absent)" if len(args) < len(typing.get_args(tp)) else "")
    names = {bool: ("true/false", "true/false"), int: ("an integer", "integers"),
             float: ("a number", "numbers"), str: ("a string", "strings")}
    return names[tp][plural]


def convert(key: str, raw: Any, tp: Any) -> Any:
    """Coerce a TOML value to a field's type (ints to floats, lists to tuples) or fail.

    Raises
    ------
    OptionError
        If ``raw`` is not of type ``tp`` (a bool is never a number; NaN and
        infinities are refused).
    """
    def bad() -> OptionError:
        return OptionError(key, f"must be {_name(tp)}, got {raw!r}")

    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        if raw is None and type(None) in typing.get_args(tp):
            return None
        for arg in typing.get_args(tp):
            if arg is type(None):
                continue
            try:
                return convert(key, raw, arg)
            except OptionError:
                continue
        raise bad()
    if origin is tuple:
        if not isinstance(raw, (list, tuple)):
            raise bad()
        item = typing.get_args(tp)[0]
        return tuple(convert(f"{key}[{i}]", v, item) for i, v in enumerate(raw))
    if tp is bool:
        if not isinstance(raw, bool):
            raise bad()
        return raw
    if tp is int:
        if isinstance(raw, bool) or not isinstance(raw, int):
            raise bad()
        return int(raw)
    if tp is float:
        if isinstance(raw, bool) or not isinstance(raw, (int, float)) or not math.isfinite(raw):
            raise bad()
        return float(raw)
    if tp is str:
        if not isinstance(raw, str):
            raise bad()
        return raw
    raise TypeError(f"option {key} has an unsupported type {tp}")  # pragma: no cover


def plain(value: Any) -> Any:
    """Tuples (nested) as lists, for TOML and for :func:`convert`."""
    return [plain(v) for v in value] if isinstance(value, tuple) else value


def toml_value(value: Any) -> str:
    """A scalar or list as inline TOML; floats in their shortest round-trip form."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    if isinstance(value, int):
        return str(value)
    return repr(float(value))
