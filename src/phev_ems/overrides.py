"""``key = value`` overrides of a (possibly nested) config dataclass, checked field by field.

A key is a field name anywhere in the dataclass tree (``gamma``, or ``soc0_low`` when it lives
in a nested ``env`` settings dataclass) or a dotted path (``env.soc0_low``). Unknown keys are an
error with did-you-mean suggestions; a value must match the type of the field's default (an int
is accepted for a float field and converted). Nothing here knows the training config's fields.
"""

from __future__ import annotations

import dataclasses
import difflib
from typing import Any

from .errors import InputError


def leaf_paths(obj, prefix: tuple = ()) -> dict[tuple, Any]:
    """{path: default value} of every non-dataclass field, recursing into nested dataclasses."""
    out = {}
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value) and not isinstance(value, type):
            out.update(leaf_paths(value, prefix + (f.name,)))
        else:
            out[prefix + (f.name,)] = value
    return out


def resolve_key(obj, key: str, where: str = "") -> tuple:
    """The field path of ``key`` (a field name or dotted path); InputError if unknown."""
    paths = leaf_paths(obj)
    dotted = {".".join(p): p for p in paths}
    if key in dotted:
        return dotted[key]
    matches = [p for p in paths if p[-1] == key]
    if len(matches) == 1:
        return matches[0]
    at = f" in {where}" if where else ""
    if len(matches) > 1:
        names = ", ".join(".".join(p) for p in matches)
        raise InputError(f"ambiguous key '{key}'{at}: use one of {names}")
    names = sorted(set(dotted) | {p[-1] for p in paths})
    close = difflib.get_close_matches(key, names, n=3, cutoff=0.6)
    hint = f"; did you mean {' or '.join(repr(c) for c in close)}?" if close else ""
    raise InputError(f"unknown key '{key}'{at}{hint}")


def check_value(key: str, value, default, where: str = ""):
    """``value`` converted to the type of ``default``; InputError on a mismatch."""
    at = f" in {where}" if where else ""
    kind = type(default)
    if default is None:
        return value
    if kind is bool:
        ok = isinstance(value, bool)
    elif kind is int:
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif kind is float:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        value = float(value) if ok else value
    elif kind in (tuple, list):
        ok = isinstance(value, (list, tuple))
        value = kind(value) if ok else value
    else:
        ok = isinstance(value, kind)
    if not ok:
        raise InputError(f"'{key}'{at} must be {kind.__name__} (like its default {default!r}), "
                         f"got {type(value).__name__} {value!r}")
    return value


def _set(obj, path: tuple, value):
    if len(path) == 1:
        return dataclasses.replace(obj, **{path[0]: value})
    return dataclasses.replace(obj, **{path[0]: _set(getattr(obj, path[0]), path[1:], value)})


def apply_overrides(obj, overrides: dict, where: str = ""):
    """A copy of the dataclass ``obj`` with ``overrides`` ({key: value}) applied."""
    paths = leaf_paths(obj)
    for key, value in overrides.items():
        path = resolve_key(obj, key, where)
        obj = _set(obj, path, check_value(key, value, paths[path], where))
    return obj


def get_value(obj, key: str):
    """The value of ``key`` (field name or dotted path) in ``obj``."""
    for name in resolve_key(obj, key):
        obj = getattr(obj, name)
    return obj


def as_flat_dict(obj) -> dict:
    """{dotted path: value} of every leaf field (JSON-friendly record of a config)."""
    return {".".join(p): (list(v) if isinstance(v, tuple) else v)
            for p, v in leaf_paths(obj).items()}
