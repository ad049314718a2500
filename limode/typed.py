"""Typed config dataclasses: every field converted to and checked against its annotation.

A leaf module (no other limode imports), so that config sections can live next to the layers
they configure (`limode.moe.dymoes.DyMoESConfig`) without those layers importing `limode.config`.
"""
from __future__ import annotations

import argparse
import dataclasses
import inspect
import math
import numbers
import re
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


def field_docs(cls) -> dict[str, str]:
    """{field name: its entry in the class docstring's "Fields:" section}, each entry one line;
    a subclass's entries override, and add to, those of the classes it extends.

    An entry is `name: text` (or `a / b: text` for fields that share it), continued on lines
    indented deeper; the section ends at a blank line or where the indentation falls back."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        out.update(_own_field_docs(klass))
    return out


def _own_field_docs(cls) -> dict[str, str]:
    lines = inspect.cleandoc(cls.__dict__.get("__doc__") or "").splitlines()
    start = next((i for i, line in enumerate(lines) if line.strip() == "Fields:"), None)
    if start is None:
        return {}

    def indent(line: str) -> int:
        return len(line) - len(line.lstrip())

    # a docstring's first line has lost its indentation: "Fields:" there heads what follows it
    base, entry = indent(lines[start]) if start else -1, None
    names: list[str] = []
    out: dict[str, str] = {}
    for line in lines[start + 1:]:
        if not line.strip() or indent(line) <= base:
            break
        m = re.match(r"([A-Za-z_]\w*(?:\s*/\s*[A-Za-z_]\w*)*):\s(.*)$", line.strip())
        if entry is None or indent(line) <= entry:
            if m is None:
                raise ValueError(f"{cls.__name__}'s docstring: {line.strip()!r} is not a `name: text` Fields entry")
            entry, names = indent(line), [n.strip() for n in m.group(1).split("/")]
            for n in names:
                out[n] = m.group(2).strip()
        else:
            for n in names:
                out[n] += " " + line.strip()
    return out


def field_doc(cls, name: str) -> str:
    """The docstring entry of dataclass field `cls.name` (`field_docs`), without its final full
    stop: the one text of a setting's meaning, which a command-line flag's help is made from.
    A field that is not there, or has no entry, is an error naming it."""
    if name not in {f.name for f in dataclasses.fields(cls)}:
        raise ValueError(f"{cls.__name__} has no field {name!r}")
    docs = field_docs(cls)
    if name not in docs:
        raise ValueError(f"{cls.__name__}.{name} has no entry in its docstring's Fields: section")
    return docs[name].removesuffix(".")


def from_dict(cls, d: dict[str, Any]):
    """Rebuild a (nested) config dataclass from `asdict` output, rejecting unknown keys."""
    if not isinstance(d, dict):
        raise ValueError(f"expected a mapping for {cls.__name__}, got {type(d).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(d) - set(fields)
    if unknown:
        raise ValueError(f"{cls.__name__}: unknown keys {sorted(unknown)}")
    return cls(**d)  # nested sections (dicts) are converted and checked by the typed classes


__all__ = ["Typed", "at_least", "positive", "check_choice", "field_doc", "field_docs", "from_dict", "range_text"]


def int_in(low: int, high: int | None = None):
    """An argparse type: an integer in [low, high]; anything else is a usage error naming the flag."""
    def parse(raw: str) -> int:
        try:
            v = int(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {raw!r}") from None
        if v < low or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"must be {range_text(low, high)}, got {v}")
        return v
    return parse


def ints_in(low: int, high: int | None = None):
    """An argparse type: comma-separated integers, each in [low, high] (`10,30,100`)."""
    one = int_in(low, high)

    def parse(raw: str) -> tuple[int, ...]:
        parts = [x.strip() for x in raw.split(",")]
        if not all(parts):
            raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {raw!r}")
        return tuple(one(x) for x in parts)
    return parse
