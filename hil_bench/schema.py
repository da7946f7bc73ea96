"""Checked config tables: a frozen dataclass per table, each field's range in its metadata.

One definition gives the type, the default, the bounds and the check; ``build`` turns a TOML
table into the dataclass or stops with one line naming the file, the key and the problem
(ConfigError, exit code 2). Field types: float, int, str, bool, another such dataclass (a
sub-table), ``X | None`` (optional: None means absent) and ``tuple[X, ...]`` of a dataclass
X (an array of tables, ``[[name]]``). A class's ``READ_APART`` names the tables of its file
that its loader reads before ``build`` (and takes out): they are allowed keys too.
``dataclasses.asdict`` of a built value gives back a table that ``build`` accepts, which is
how values are set by dotted key (config.apply_values).
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import field
from typing import Any

from hil_bench.errors import UserError


class ConfigError(UserError):
    """A config file is wrong: exit code 2, one line."""


def p(
    default: Any = dataclasses.MISSING,
    *,
    lo: float | None = None,
    hi: float | None = None,
    lo_open: bool = False,
    choices: tuple[str, ...] | None = None,
    means: str | None = None,
) -> Any:
    """A config field: ``lo``/``hi`` are inclusive bounds (``lo_open`` makes lo exclusive);
    ``means`` names what the range is ("a probability") in an out-of-range message."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "choices": choices, "means": means}
    return field(default=default, metadata=meta)


def pos(default: Any = dataclasses.MISSING, hi: float | None = None) -> Any:
    """A strictly positive number."""
    return p(default, lo=0.0, hi=hi, lo_open=True)


_TYPE_NAMES = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}


def check_value(v: Any, typ: type, meta: dict[str, Any], where: str) -> Any:
    """``v`` as a value of ``typ`` within the bounds of ``meta``, else a ConfigError."""
    ok = (
        (typ is float and isinstance(v, int | float) and not isinstance(v, bool))
        or (typ is int and isinstance(v, int) and not isinstance(v, bool))
        or (typ is not float and typ is not int and isinstance(v, typ))
    )
    if not ok:
        raise ConfigError(f"{where} must be {_TYPE_NAMES[typ]}, got {v!r}")
    if typ is float:
        v = float(v)
        if not math.isfinite(v):
            raise ConfigError(f"{where} must be finite, got {v!r}")
    choices = meta.get("choices")
    if choices and v not in choices:
        raise ConfigError(f"{where} = {v!r} is not one of {', '.join(choices)}")
    lo, hi = meta.get("lo"), meta.get("hi")
    below = lo is not None and (v <= lo if meta.get("lo_open") else v < lo)
    if below or (hi is not None and v > hi):
        if meta.get("means"):
            want = f"{meta['means']} in [{lo:g}, {hi:g}]"
        elif below:
            want = f"{'>' if meta.get('lo_open') else '>='} {lo:g}"
        else:
            want = f"<= {hi:g}"
        raise ConfigError(f"{where} = {v!r} is out of range: must be {want}")
    return v


def _optional(typ: Any) -> Any:
    """X for ``X | None``, else None."""
    if isinstance(typ, types.UnionType) or typing.get_origin(typ) is typing.Union:
        args = [a for a in typing.get_args(typ) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return None


def _array_of(typ: Any) -> Any:
    """X for ``tuple[X, ...]`` of a dataclass X, else None."""
    if typing.get_origin(typ) is tuple:
        args = typing.get_args(typ)
        if len(args) == 2 and args[1] is Ellipsis and dataclasses.is_dataclass(args[0]):
            return args[0]
    return None


def build(cls: type, data: Any, file: str, prefix: str = "") -> Any:
    """Turn the TOML table ``data`` into ``cls``, checking every key against its field."""
    section = prefix.rstrip(".") or "top level"
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: '{section}' must be a table, got {data!r}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in data:
        if key not in fields:
            allowed = [*fields, *getattr(cls, "READ_APART", ())]
            raise ConfigError(
                f"{file}: unknown key '{prefix}{key}' (allowed here: {', '.join(allowed)})"
            )
    hints = typing.get_type_hints(cls)
    values: dict[str, Any] = {}
    for name, f in fields.items():
        if data.get(name) is None:  # absent (None: an optional value asdict gave back)
            _check_has_default(f, hints[name], file, f"{prefix}{name}")
            continue
        values[name] = _value(hints[name], f, data[name], file, f"{prefix}{name}")
    obj = cls(**values)
    check = getattr(obj, "check", None)
    if check is not None:
        check(f"{file}: '{section}'")  # rules across the table's fields
    return obj


def _check_has_default(f: dataclasses.Field, typ: Any, file: str, key: str) -> None:
    if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
        if dataclasses.is_dataclass(typ):
            raise ConfigError(f"{file}: missing table '[{key}]'")
        raise ConfigError(f"{file}: missing key '{key}'")


def _value(typ: Any, f: dataclasses.Field, v: Any, file: str, key: str) -> Any:
    inner = _optional(typ)
    if inner is not None:
        typ = inner
    if dataclasses.is_dataclass(typ):
        from_scalar = getattr(typ, "from_scalar", None)  # a short form: key = value
        return build(typ, v if from_scalar is None else from_scalar(v), file, f"{key}.")
    if typing.get_args(typ) == (int, Ellipsis):  # tuple[int, ...]: an array of integers
        if not isinstance(v, list | tuple) or not v:
            raise ConfigError(f"{file}: key '{key}' must be an array of integers, got {v!r}")
        meta = dict(f.metadata)
        return tuple(check_value(e, int, meta, f"{file}: key '{key}[{i}]'")
                     for i, e in enumerate(v))
    item = _array_of(typ)
    if item is not None:
        if not isinstance(v, list | tuple):
            raise ConfigError(f"{file}: '{key}' must be an array of tables ([[{key}]]), "
                              f"got {v!r}")
        return tuple(build(item, e, file, f"{key}[{i}].") for i, e in enumerate(v))
    return check_value(v, typ, dict(f.metadata), f"{file}: key '{key}'")
