"""One generic check of values against their type annotations, for ``TrainConfig``'s fields and
the environments' ``make_params`` parameters (so a field someone adds is checked with no list
to keep).

Values come from JSON files, the command line and Python calls, so the rules are those a user
expects from the annotation, not Python's: ``bool`` is not an ``int`` (``True`` is refused for
a size), a number in a string (``"0.9"``) is not a number, a JSON list is a ``tuple[...]``, and
every ``float`` is finite and fits float32 (everything is computed in float32, where ``1e39``
is ``inf``), and every ``int`` fits int32 (JAX computes integers in 32 bits: a count past
``2**31 - 1`` overflows on the device; ``check``'s ``int_range`` sets another range, e.g. for
seeds). ``conform`` returns the value in its declared type (ints given for floats as floats,
lists for tuples as tuples, numpy scalars as Python ones).
"""

from __future__ import annotations

import collections.abc
import json
import os
import types
import typing
from pathlib import PurePath
from typing import Any, Literal, NamedTuple, Union

import numpy as np

FLOAT32_MAX = float(np.finfo(np.float32).max)


class IntRange(NamedTuple):
    """The integers a value may be, and why (the message says it)."""

    low: int
    high: int
    why: str


INT32 = IntRange(-(2**31), 2**31 - 1, "JAX computes integers in int32, past which they overflow")


class Mismatch(ValueError):
    """A value that does not fit its annotation."""


def _is_bool(value: Any) -> bool:
    return isinstance(value, bool | np.bool_)


def conform(value: Any, hint: Any) -> Any:
    """``value`` as the type ``hint`` declares; raises ``Mismatch`` when it does not fit."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is Any or hint is object:
        return value
    if hint is None or hint is type(None):
        if value is None:
            return None
        raise Mismatch
    if origin is typing.Annotated:
        return conform(value, args[0])
    if origin is Literal:
        for choice in args:  # by type too: Literal[1] must not take True
            if type(value) is type(choice) and value == choice:
                return value
        raise Mismatch
    if origin is Union or origin is types.UnionType:
        for option in sorted(args, key=lambda a: a is not type(None)):
            try:
                return conform(value, option)
            except Mismatch:
                pass
        raise Mismatch
    if hint is bool:
        if _is_bool(value):
            return bool(value)
        raise Mismatch
    if hint is int:
        if isinstance(value, int | np.integer) and not _is_bool(value):
            return int(value)
        raise Mismatch
    if hint is float:
        if isinstance(value, int | float | np.integer | np.floating) and not _is_bool(value):
            number = float(value)
            if abs(number) <= FLOAT32_MAX:  # False for nan and inf too
                return number
        raise Mismatch
    if hint is str:
        if isinstance(value, str):
            return value
        raise Mismatch
    if isinstance(hint, type) and issubclass(hint, PurePath):
        if isinstance(value, str | os.PathLike):
            return value
        raise Mismatch
    if origin is tuple:
        if not isinstance(value, tuple | list):
            raise Mismatch
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(conform(v, args[0]) for v in value)
        if args and len(args) != len(value):
            raise Mismatch
        return tuple(conform(v, a) for v, a in zip(value, args, strict=False)) if args else value
    if origin in (list, collections.abc.Sequence):
        if isinstance(value, np.ndarray) and value.ndim == 1:
            value = value.tolist()
        if not isinstance(value, tuple | list):
            raise Mismatch
        items = [conform(v, args[0]) for v in value] if args else list(value)
        return items if origin is list else tuple(items)
    if origin in (dict, collections.abc.Mapping):
        if not isinstance(value, dict):
            raise Mismatch
        if not args:
            return value
        return {conform(k, args[0]): conform(v, args[1]) for k, v in value.items()}
    if isinstance(hint, type):
        if isinstance(value, hint):
            return value
        raise Mismatch
    return value  # a typing form this checker does not know: not checked


def describe(hint: Any) -> str:
    """What ``hint`` allows, in words a JSON or command-line user reads."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is typing.Annotated:
        return describe(args[0])
    if hint is None or hint is type(None):
        return "None (null in JSON)"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in args)
    if origin is Union or origin is types.UnionType:
        options = [describe(a) for a in args if a is not type(None)]
        none = [describe(None)] if type(None) in args else []
        return " or ".join(options + none)
    if hint is bool:
        return "true or false"
    if hint is int:
        return "an integer"
    if hint is float:
        return f"a finite number that fits float32 (|x| <= {FLOAT32_MAX:.4g})"
    if hint is str:
        return "a string"
    if isinstance(hint, type) and issubclass(hint, PurePath):
        return "a path"
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return f"a list of {_plural(args[0])}"
        if args and len(set(args)) == 1:
            return f"a list of {len(args)} {_plural(args[0])}"
        if args:
            return f"a list of {len(args)}: " + ", ".join(f"({describe(a)})" for a in args)
        return "a list"
    if origin in (list, collections.abc.Sequence):
        return f"a list of {_plural(args[0])}" if args else "a list"
    if origin in (dict, collections.abc.Mapping):
        return "a JSON object (a dict)"
    return getattr(hint, "__name__", str(hint))


_PLURALS = {
    bool: "bools (true or false)",
    int: "integers",
    float: f"finite numbers that fit float32 (|x| <= {FLOAT32_MAX:.4g})",
    str: "strings",
}


def _plural(hint: Any) -> str:
    return _PLURALS.get(hint) or f"items that are each {describe(hint)}"


def _given(value: Any, hint: Any) -> str:
    """How the message shows the value given; a number or bool in quotes ("0.9", "false")
    gets a hint."""
    if isinstance(value, str):
        try:
            conform(json.loads(value), hint)
            return f"the string {value!r} (write {value} without quotes)"
        except (json.JSONDecodeError, Mismatch):
            pass
    return f"{value!r} ({type(value).__name__})"


def _ints(value: Any) -> list[int]:
    """The integers of a conformed value: itself, or the items of a list or tuple (a dict's
    values are free-form, ``Any``, and are not looked into)."""
    items = value if isinstance(value, tuple | list) else [value]
    return [v for v in items if isinstance(v, int) and not isinstance(v, bool)]


def check(where: str, name: str, value: Any, hint: Any, int_range: IntRange = INT32) -> Any:
    """``conform(value, hint)``, or one ``ValueError`` line naming ``where`` and ``name``, what
    is allowed and the value given; its integers must lie in ``int_range`` (int32's)."""
    try:
        conformed = conform(value, hint)
    except Mismatch:
        raise ValueError(
            f"{where}{name} must be {describe(hint)}, got {_given(value, hint)}"
        ) from None
    low, high, why = int_range
    for v in _ints(conformed):
        if not low <= v <= high:
            bound = f"at most {high}" if v > high else f"at least {low}"
            what = "integers of " if isinstance(conformed, tuple | list) else ""
            raise ValueError(f"{where}{name} must be {what}{bound} ({why}), got {value!r}")
    return conformed


def check_all(where: str, hints: dict[str, Any], values: dict[str, Any]) -> dict[str, Any]:
    """Every entry of ``values`` checked against ``hints`` (names without a hint: unchecked)."""
    return {k: check(where, k, v, hints.get(k, Any)) for k, v in values.items()}
