"""Small shared helpers: atomic file writes, seeding, cache paths."""
from __future__ import annotations

import json
import os
import random
import tempfile
from pathlib import Path

import numpy as np
import torch


def cache_dir() -> Path:
    """Root for cached demos and language embeddings ($LIMODE_CACHE, else ~/.cache/limode)."""
    return Path(os.environ.get("LIMODE_CACHE", Path.home() / ".cache" / "limode"))


def atomic_path(path: Path):
    """A temporary sibling of `path`; rename it over `path` once fully written."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def write_json_atomic(path: Path, obj) -> None:
    tmp = atomic_path(path)
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
