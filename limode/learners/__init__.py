"""Learner registry: `@register("name")` on a Learner subclass; one file per learner.

Every module of this package is imported on first lookup, so a new learner is one new file with
its decorator and nothing else."""
from __future__ import annotations

import importlib
import pkgutil

LEARNERS: dict[str, type] = {}
_loaded = False


def register(name: str):
    def deco(cls):
        LEARNERS[name] = cls
        return cls
    return deco


def _load_all() -> None:
    global _loaded
    if not _loaded:
        for mod in pkgutil.iter_modules(__path__):
            importlib.import_module(f"{__name__}.{mod.name}")
        _loaded = True


def get_learner(name: str):
    _load_all()
    if name not in LEARNERS:
        raise ValueError(f"unknown method {name!r}; available: {', '.join(sorted(LEARNERS))}")
    return LEARNERS[name]


def make_learner(name: str, policy, cfg):
    """Learner `name` on `policy` with its section of the run config `cfg` and the lifelong TrainConfig."""
    return get_learner(name)(policy, cfg.lifelong, cfg.learners.get(name))


def for_checkpoint(adapters: dict | None):
    """The learner class that rebuilds and runs a checkpoint whose spec holds `adapters` (its
    "adapters" entry): the one listing that kind in `adapter_kinds`, the plain Learner without."""
    _load_all()
    from limode.learners.base import Learner

    if not adapters:
        return Learner
    kind = adapters.get("kind")
    for name in sorted(LEARNERS):
        if kind in LEARNERS[name].adapter_kinds:
            return LEARNERS[name]
    known = sorted({k for c in LEARNERS.values() for k in c.adapter_kinds})
    raise ValueError(f"adapters of kind {kind!r} cannot be rebuilt (known: {', '.join(known)})"
                     + (f": {adapters['note']}" if "note" in adapters else ""))


def available() -> list[str]:
    _load_all()
    return sorted(LEARNERS)
