"""Learner registry: `@register("name")` on a Learner subclass; one file per learner."""
from __future__ import annotations

import importlib

LEARNERS: dict[str, type] = {}
_MODULES = ("seqft", "er", "tail", "limode", "multitask")


def register(name: str):
    def deco(cls):
        LEARNERS[name] = cls
        return cls
    return deco


def get_learner(name: str):
    for m in _MODULES:
        importlib.import_module(f"limode.learners.{m}")
    if name not in LEARNERS:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(sorted(LEARNERS))}")
    return LEARNERS[name]


def available() -> list[str]:
    for m in _MODULES:
        importlib.import_module(f"limode.learners.{m}")
    return sorted(LEARNERS)
