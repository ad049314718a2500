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


def _umask() -> int:
    try:  # Linux: read it, rather than set and restore it (a race with other threads)
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_path(path: Path):
    """A temporary sibling of `path`; rename it over `path` once fully written. It gets the mode a
    plainly created file would (mkstemp's is 0600: results unreadable by a group that shares them)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.fchmod(fd, 0o666 & ~_umask())
    os.close(fd)
    return Path(tmp)


def provenance() -> dict:
    """What produced a result: package version, git commit (and whether the tree had edits) when
    the package runs from a checkout, torch, numpy and Python versions, the host's CPU count."""
    import platform
    import subprocess

    import limode

    out = {"limode": limode.__version__, "torch": torch.__version__, "numpy": np.__version__,
           "python": platform.python_version(), "cpus": os.cpu_count()}
    root = Path(limode.__file__).resolve().parent.parent
    if not (root / ".git").exists():  # an installed package: no commit (not some enclosing repo's)
        return out
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10)
        if commit.returncode == 0:
            dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                                   capture_output=True, text=True, timeout=10)
            out["commit"] = commit.stdout.strip()
            out["dirty"] = bool(dirty.stdout.strip())
    except (OSError, subprocess.TimeoutExpired):
        pass
    return out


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


class NonFiniteLoss(ValueError):
    """Training produced a NaN / inf loss or gradient: stopped before the step, nothing saved."""


def optimizer_step(opt: torch.optim.Optimizer, loss: torch.Tensor, grad_clip: float) -> float:
    """One step on `loss` (backward, gradient-norm clipping over the optimiser's parameters,
    update); returns the loss. A non-finite loss or gradient norm raises NonFiniteLoss before the
    weights change, so a diverged run stops instead of writing NaN weights or zero results."""
    value = float(loss.detach())
    if not np.isfinite(value):
        raise NonFiniteLoss(f"loss is {value} (learning rate {opt.param_groups[0]['lr']:g}; a lower one, or "
                            f"the data, is where to look)")
    opt.zero_grad(set_to_none=True)
    loss.backward()
    norm = torch.nn.utils.clip_grad_norm_([p for g in opt.param_groups for p in g["params"]], grad_clip)
    if not torch.isfinite(norm):
        raise NonFiniteLoss(f"gradient norm is {float(norm)} at loss {value:.4g} (learning rate "
                            f"{opt.param_groups[0]['lr']:g})")
    opt.step()
    return value
