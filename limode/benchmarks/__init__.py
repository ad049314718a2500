"""Benchmark registry (a `limode.registry.Registry`): `@BENCHMARKS.register("name")` on a
benchmark class in its own module; simulators load on first use, not on import."""
from __future__ import annotations

import importlib

from limode.registry import Registry

MODULES = ("limode.benchmarks.metaworld", "limode.benchmarks.libero")  # libero's simulator needs the [libero] extra


def _load_all() -> None:
    for m in MODULES:
        importlib.import_module(m)


BENCHMARKS = Registry("benchmark", load=_load_all)


def get_benchmark(name: str):
    return BENCHMARKS[name]()
