"""Validators shared by every typed config (matting_render.config, reflow6d.config): no numpy, no torch.

Each validator takes `path` (the file or command-line text the value came from, named first in the message),
`where` (the dotted key, e.g. `scene.distance_mm`) and the value; it returns the checked value or raises one
`InputError(path, "where: problem")`, which the CLIs print on one line (exit code 2).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Iterable
from typing import Any

from .errors import InputError


def err(path, where: str, problem: str) -> InputError:
    """The InputError for a bad value at key `where` (no prefix when `where` is empty)."""
    return InputError(path, f"{where}: {problem}" if where else problem)


def check_keys(path, where: str, data: dict, known) -> None:
    """Refuse a key of `data` that is not in `known`: a dataclass (its fields but `path`) or names."""
    if dataclasses.is_dataclass(known):
        known = {f.name for f in dataclasses.fields(known)} - {"path"}
    known = set(known)
    for key in data:
        if key not in known:
            raise err(path, where, f"unknown key '{key}' (known: {', '.join(sorted(known))})")


def number(path, where: str, v, kind=float, lo=None, hi=None, lo_open: bool = False, hi_open: bool = False):
    """A finite int (`kind=int`, bools refused) or number (`kind=float`, converted) in [lo, hi]; `lo_open` /
    `hi_open` exclude the bound itself."""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (kind is int and not isinstance(v, int)):
        raise err(path, where, f"expected {'an integer' if kind is int else 'a number'}, got {v!r}")
    if not math.isfinite(v):
        raise err(path, where, f"expected a finite number, got {v!r}")
    v = kind(v)
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise err(path, where, f"must be {'>' if lo_open else '>='} {lo}, got {v}")
    if hi is not None and (v > hi or (hi_open and v == hi)):
        raise err(path, where, f"must be {'<' if hi_open else '<='} {hi}, got {v}")
    return v


def number_range(path, where: str, v, kind=float, lo=None) -> tuple:
    """A [min, max] pair of `number`s >= lo with min <= max (a scalar means min == max)."""
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        v = [v, v]
    if not isinstance(v, (list, tuple)) or len(v) != 2:
        raise err(path, where, f"expected [min, max], got {v!r}")
    a, b = (number(path, where, x, kind, lo) for x in v)
    if a > b:
        raise err(path, where, f"min {a} > max {b}")
    return (a, b)


def choice(path, where: str, v, options: Iterable):
    """One of `options` (compared with ==)."""
    options = tuple(options)
    if v not in options:
        raise err(path, where, f"expected one of {', '.join(map(str, options))}, got {v!r}")
    return v


def boolean(path, where: str, v) -> bool:
    """true or false (YAML booleans only: 0, 1 and 'yes' strings are refused)."""
    if not isinstance(v, bool):
        raise err(path, where, f"expected true or false, got {v!r}")
    return v


def string(path, where: str, v, nonempty: bool = False, none_as_empty: bool = False) -> str:
    """A string (null read as "" when `none_as_empty`; "" refused when `nonempty`)."""
    if v is None and none_as_empty:
        v = ""
    if not isinstance(v, str):
        raise err(path, where, f"expected a string, got {v!r}")
    if nonempty and not v:
        raise err(path, where, "expected a non-empty string")
    return v


def section(path, where: str, data, cls, convert: dict[str, Callable[[str, Any], Any]]) -> Any:
    """A mapping (null: {}) -> `cls(**checked)`: keys checked against the dataclass, each value passed through
    `convert[key](dotted_key, value)` when present; a missing required field is an error too."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise err(path, where, f"expected a mapping, got {type(data).__name__}")
    check_keys(path, where, data, cls)
    kwargs = {}
    for key, value in data.items():
        fn = convert.get(key)
        kwargs[key] = fn(f"{where}.{key}" if where else key, value) if fn else value
    try:
        return cls(**kwargs)
    except TypeError as e:  # a missing required key
        raise err(path, where, str(e).split("__init__() ")[-1]) from None


def read_yaml(path) -> Any:
    """A config file's YAML document (io.read_yaml: a missing file or invalid YAML is an InputError)."""
    from .io import read_yaml as read

    return read(path, "config file")
