"""Benchmark registry: name -> benchmark class (imported lazily, simulators load on first use)."""
from __future__ import annotations

import importlib

BENCHMARKS = {
    "metaworld": "limode.benchmarks.metaworld:MetaWorldBenchmark",
    "libero": "limode.benchmarks.libero:LiberoBenchmark",  # needs the [libero] extra
}


def get_benchmark(name: str):
    if name not in BENCHMARKS:
        raise ValueError(f"unknown benchmark {name!r}; available: {', '.join(BENCHMARKS)}")
    module, cls = BENCHMARKS[name].split(":")
    return getattr(importlib.import_module(module), cls)()
