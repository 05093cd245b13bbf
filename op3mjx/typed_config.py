"""Typed dataclass fields from command-line strings and JSON dicts: `--set` values, stored configs.

`convert(value, hint, name)` parses a value by its field's type hint (ints, floats, bools as true/false,
tuples as comma lists, `none` for optional fields, nested dataclasses from dicts); `from_dict` builds a
dataclass from a JSON dict; `apply_overrides` replaces nested fields by dotted paths. Every failure is a
`RunConfigError` naming the key. Floats must be finite: NaN and +-inf are refused wherever a setting is
parsed (`convert`), and `finite_float` / `finite_floats` are the argparse types of every float flag.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import numbers
import types
import typing
from collections.abc import Mapping
from typing import Any

import numpy as np


class RunConfigError(ValueError):
    """Bad input or an out-dir conflict, detected before anything is built or compiled (CLI exit code 2)."""


def _is_union(hint) -> bool:
    return typing.get_origin(hint) is typing.Union or isinstance(hint, types.UnionType)


def type_name(hint) -> str:
    return getattr(hint, "__name__", None) if not typing.get_args(hint) else str(hint).replace("typing.", "")


def _is_pairs(args: tuple) -> bool:
    """Whether tuple[args] is tuple[tuple[str, Any], ...]: (key, value) pairs, stored as a JSON object."""
    return len(args) == 2 and args[1] is Ellipsis and typing.get_args(args[0]) == (str, Any)


def convert(value: Any, hint: Any, name: str) -> Any:
    """`value` (typed, or a string from the command line) as type `hint`; ValueError names `name`."""
    original = value

    def fail(why=""):
        raise RunConfigError(f"{name}: cannot use {original!r} as {type_name(hint) or hint}{why}")

    if hint is Any:
        if isinstance(value, str):
            try:
                return json.loads(value)
            except ValueError:
                return value
        return value
    if _is_union(hint):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None or (isinstance(value, str) and value.strip().lower() in ("none", "null")):
            if len(args) < len(typing.get_args(hint)):
                return None
            fail()
        errors = []
        for a in args:
            try:
                return convert(value, a, name)
            except RunConfigError as e:
                errors.append(e)
        if len(errors) == 1:  # Optional[X]: X's own reason
            raise errors[0]
        fail()
    origin = typing.get_origin(hint)
    if origin is tuple:
        args = typing.get_args(hint)
        if _is_pairs(args) and isinstance(value, (Mapping, list, tuple)):  # stored as {key: value} or [[k, v]]
            items = value.items() if isinstance(value, Mapping) else value
            if not all(isinstance(kv, (list, tuple)) and len(kv) == 2 for kv in items):
                fail(" (needs (key, value) pairs)")
            return tuple((convert(k, str, name), tuple(v) if isinstance(v, list) else v) for k, v in items)
        if isinstance(value, str):
            text = value.strip().strip("()[]").strip()
            value = [v.strip() for v in text.split(",")] if text else []
        if not isinstance(value, (list, tuple)):
            fail()
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(convert(v, args[0], name) for v in value)
        if len(args) != len(value):
            fail(f" (needs {len(args)} values)")
        return tuple(convert(v, a, name) for v, a in zip(value, args))
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            return value
        if isinstance(value, dict):
            return from_dict(hint, value, name)
        fail(f" (set its fields one by one: {name}.<field>)")
    if hint is bool:
        if isinstance(value, (bool, np.bool_)):
            return bool(value)
        if isinstance(value, str) and value.strip().lower() in ("true", "1", "yes", "on"):
            return True
        if isinstance(value, str) and value.strip().lower() in ("false", "0", "no", "off"):
            return False
        fail(" (use true or false)")
    if hint is int:
        if isinstance(value, (bool, np.bool_)):
            fail()
        if isinstance(value, numbers.Integral):
            return int(value)
        if isinstance(value, str):
            try:
                return int(value)
            except ValueError:
                try:
                    f = float(value)
                except ValueError:
                    fail()
                value = f
        if isinstance(value, numbers.Real) and float(value).is_integer():
            return int(value)
        fail()
    if hint is float:
        if isinstance(value, (bool, np.bool_)):
            fail()
        if isinstance(value, str):
            try:
                value = float(value)
            except ValueError:
                fail()
        if not isinstance(value, numbers.Real):
            fail()
        if not math.isfinite(value):
            fail(" (settings must be finite numbers)")
        return float(value)
    if hint is str:
        if isinstance(value, str):
            return value
        fail()
    return value


def finite_float(text: str) -> float:
    """argparse `type=` of a float flag: the number in `text`, refusing NaN and +-inf (one-line usage error)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def finite_floats(text: str) -> tuple[float, ...]:
    """argparse `type=` of a comma-separated list of floats (`0.5,1.5`), each finite (`finite_float`)."""
    try:
        return tuple(finite_float(v.strip()) for v in text.split(",") if v.strip())
    except argparse.ArgumentTypeError as err:
        raise argparse.ArgumentTypeError(f"expected comma-separated finite numbers, got {text!r} ({err})") from None


def from_dict(cls: type, data: dict, name: str = "") -> Any:
    """Dataclass `cls` from a (JSON) dict, converting every field by its type; unknown keys raise.
    Fields an old file lacks take `cls.LEGACY_FIELDS`' values where it has them (scene.SimConfig)."""
    hints = typing.get_type_hints(cls)
    data = {**getattr(cls, "LEGACY_FIELDS", {}), **data}
    unknown = sorted(set(data) - set(hints))
    if unknown:
        raise RunConfigError(f"unknown field(s) {unknown} for {cls.__name__}; valid: {sorted(hints)}")
    prefix = f"{name}." if name else ""
    kwargs = {k: convert(v, hints[k], prefix + k) for k, v in data.items()}
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise RunConfigError(f"invalid {cls.__name__}: {e}") from e


def field_keys(cls: type, prefix: str = "") -> list[tuple[str, Any, Any]]:
    """[(dotted key, type, default)] of `cls`'s fields, nested dataclasses expanded."""
    hints, out = typing.get_type_hints(cls), []
    for f in dataclasses.fields(cls):
        default = f.default if f.default is not dataclasses.MISSING else None
        if dataclasses.is_dataclass(hints[f.name]):
            out += field_keys(hints[f.name], f"{prefix}{f.name}.")
        else:
            out.append((prefix + f.name, hints[f.name], default))
    return out


def apply_overrides(obj: Any, overrides: list[tuple[list[str], Any]], name: str) -> Any:
    """`obj` (a dataclass) with nested overrides ([path components], value) applied by type."""
    hints = typing.get_type_hints(type(obj))
    direct, nested = {}, {}
    for path, value in overrides:
        head = path[0]
        if head not in hints:
            valid = ", ".join(k for k, _, _ in field_keys(type(obj), f"{name}."))
            raise RunConfigError(f"unknown key {name}.{'.'.join(path)}; valid keys: {valid}")
        if len(path) == 1:
            direct[head] = convert(value, hints[head], f"{name}.{head}")
        elif dataclasses.is_dataclass(hints[head]) or dataclasses.is_dataclass(getattr(obj, head)):
            nested.setdefault(head, []).append((path[1:], value))
        else:
            raise RunConfigError(f"{name}.{head} has no sub-fields (got {name}.{'.'.join(path)})")
    for head, sub in nested.items():
        direct[head] = apply_overrides(direct.get(head, getattr(obj, head)), sub, f"{name}.{head}")
    try:
        return dataclasses.replace(obj, **direct)
    except (TypeError, ValueError) as e:
        raise RunConfigError(f"invalid {name} settings: {e}") from e


def pairs(overrides: Any, what: str) -> list[tuple[str, Any]]:
    if isinstance(overrides, dict):
        overrides = list(overrides.items())
    out = []
    for item in overrides:
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str) and item[0]):
            raise RunConfigError(f"{what} must be (key, value) pairs, got {item!r}")
        out.append((item[0], item[1]))
    return out

