"""Learner registry (a `limode.registry.Registry`): `@register("name")` on a Learner subclass; one file per learner.

Every module of this package is imported on first lookup, so a new learner is one new file with
its decorator and nothing else."""
from __future__ import annotations

import importlib
import pkgutil

from limode.registry import Registry


def _load_all() -> None:
    for mod in pkgutil.iter_modules(__path__):
        importlib.import_module(f"{__name__}.{mod.name}")


LEARNERS = Registry("method", load=_load_all)
register = LEARNERS.register  # `@register("name")` on a Learner subclass


def get_learner(name: str):
    return LEARNERS[name]


def make_learner(name: str, policy, cfg):
    """Learner `name` on `policy` with its section of the run config `cfg` and the lifelong TrainConfig."""
    return get_learner(name)(policy, cfg.lifelong, cfg.learners.get(name))


def for_checkpoint(adapters: dict | None):
    """The learner class that rebuilds and runs a checkpoint whose spec holds `adapters` (its
    "adapters" entry): the one listing that kind in `adapter_kinds`, the plain Learner without."""
    from limode.learners.base import Learner

    if not adapters:
        return Learner
    kind = adapters.get("kind")
    for name in LEARNERS.names():
        if kind in LEARNERS[name].adapter_kinds:
            return LEARNERS[name]
    known = sorted({k for _, c in LEARNERS.items() for k in c.adapter_kinds})
    raise ValueError(f"adapters of kind {kind!r} cannot be rebuilt (known: {', '.join(known)})"
                     + (f": {adapters['note']}" if "note" in adapters else ""))


def available() -> list[str]:
    return LEARNERS.names()
