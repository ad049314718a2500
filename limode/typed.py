"""Typed config dataclasses: every field converted to and checked against its annotation.

A leaf module (no other limode imports), so that config sections can live next to the layers
they configure (`limode.moe.dymoes.DyMoESConfig`) without those layers importing `limode.config`.
"""
from __future__ import annotations

import dataclasses
import math
import numbers
import types
import typing
from typing import Any

_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """`value` as the annotated type `hint` (int, float, bool, str, tuple[X, ...], X | None, a
    config dataclass); text from the command line is parsed. ValueError names `where`."""
    origin, args = typing.get_origin(hint), typing.get_args(hint)

    def bad(expected: str):
        return ValueError(f"{where}: expected {expected}, got {value!r}")

    if origin in (typing.Union, types.UnionType):
        if type(None) in args and (value is None or (isinstance(value, str) and value.lower() in ("none", "null"))):
            return None
        rest = [a for a in args if a is not type(None)]
        if len(rest) == 1:
            return _coerce(value, rest[0], where)
        return value
    if origin is tuple:
        if isinstance(value, str):  # "a,b" from the command line; a single name is a 1-tuple
            value = [v.strip() for v in value.split(",") if v.strip()]
        elif isinstance(value, (numbers.Number, bool)):
            value = [value]  # `--set seeds=3`: one element
        if not isinstance(value, (list, tuple, range)):
            raise bad("a list")
        return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
    if dataclasses.is_dataclass(hint):
        if isinstance(value, hint):
            value.__post_init__()  # a section edited in place is checked again with its parent
            return value
        if isinstance(value, dict):
            return from_dict(hint, value)
        raise bad(f"a {hint.__name__} mapping")
    if hint is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.strip().lower() in _TRUE + _FALSE:
            return value.strip().lower() in _TRUE
        if isinstance(value, numbers.Integral) and value in (0, 1):
            return bool(value)
        raise bad("true or false")
    if hint is int:
        if isinstance(value, numbers.Real) and not isinstance(value, bool) and float(value).is_integer():
            return int(value)  # 3, 3.0, numpy integers; never a flag
        if isinstance(value, str):
            try:
                return int(value.strip())
            except ValueError:
                pass
        raise bad("an integer")
    if hint is float:
        if isinstance(value, numbers.Real) and not isinstance(value, bool):
            return float(value)
        if isinstance(value, str):
            try:
                return float(value.strip())
            except ValueError:
                pass
        raise bad("a number")
    if hint is str:
        if isinstance(value, str):
            return value
        raise bad("text")
    return value


class Typed:
    """Config dataclasses check and convert every field to its annotated type on construction
    (and when `apply_set` changes one), then run their own `validate`."""

    def __post_init__(self):
        hints = typing.get_type_hints(type(self))
        for f in dataclasses.fields(self):
            setattr(self, f.name, _coerce(getattr(self, f.name), hints[f.name], f"{type(self).__name__}.{f.name}"))
        self.validate()

    def validate(self) -> None:
        pass


def at_least(obj, name: str, low, optional: bool = False) -> None:
    v = getattr(obj, name)
    if optional and v is None:
        return
    if not (v >= low and math.isfinite(v)):
        raise ValueError(f"{type(obj).__name__}.{name} must be >= {low}{' (or None)' if optional else ''}, got {v!r}")


def positive(obj, name: str, allow_inf: bool = False) -> None:
    v = getattr(obj, name)
    if not (v > 0 and (allow_inf or math.isfinite(v))):
        raise ValueError(f"{type(obj).__name__}.{name} must be a {'' if allow_inf else 'finite '}number > 0, got {v!r}")


def range_text(low, high=None) -> str:
    """How an allowed range reads in an error: '>= low' or 'in [low, high]'."""
    return f">= {low}" if high is None else f"in [{low}, {high}]"


def check_choice(name: str, value: str, choices: tuple[str, ...]):
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")


def from_dict(cls, d: dict[str, Any]):
    """Rebuild a (nested) config dataclass from `asdict` output, rejecting unknown keys."""
    if not isinstance(d, dict):
        raise ValueError(f"expected a mapping for {cls.__name__}, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    return cls(**d)  # nested sections (dicts) are converted and checked by the typed classes


__all__ = ["Typed", "at_least", "positive", "check_choice", "from_dict", "range_text"]
