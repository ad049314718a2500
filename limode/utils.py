"""Small shared helpers: atomic file writes, seeding, cache paths."""
from __future__ import annotations

import contextlib
import errno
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


def cpu_model() -> str:
    """The CPU's model name with its family and model numbers (Linux: /proc/cpuinfo; a VM may
    name only the vendor line, "AMD EPYC"), else what platform reports."""
    import platform

    try:
        fields = {}
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            fields.setdefault(key.strip(), value.strip())
        if fields.get("model name"):
            return f"{fields['model name']} (family {fields.get('cpu family', '?')}, model {fields.get('model', '?')})"
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance() -> dict:
    """What produced a result: package version, git commit (and whether the tree had edits) when
    the package runs from a checkout, torch, numpy and Python versions, the host's CPU count and
    model and the vector kernels torch chose (AVX2, AVX512: another choice sums floats in another
    order, so the same code and seed train along another trajectory)."""
    import platform
    import subprocess

    import limode

    out = {"limode": limode.__version__, "torch": torch.__version__, "numpy": np.__version__,
           "python": platform.python_version(), "cpus": os.cpu_count(), "cpu": cpu_model(),
           "cpu_capability": torch.backends.cpu.get_cpu_capability()}
    if torch.cuda.is_initialized():  # a run that trained on a GPU (RunConfig.device): which one
        out["cuda_device"] = torch.cuda.get_device_name()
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


@contextlib.contextmanager
def atomic_write(path: Path):
    """`with atomic_write(path) as tmp:` write the file `tmp` (any writer: json, h5py, torch,
    safetensors, matplotlib); when the block ends it is synced and renamed over `path`, and when
    the block raises it is removed, so `path` is either its old self or complete, never half-written."""
    path = Path(path)
    tmp = atomic_path(path)
    try:
        try:
            yield tmp
        except OSError as e:
            if e.filename is None:  # name the file (some writers raise OSError without it)
                raise OSError(e.errno, e.strerror or str(e), str(path)) from e
            raise
        except Exception as e:
            # writers that hide ENOSPC in their own error type (safetensors, torch.save, h5py)
            if disk_full(path.parent):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path)) from e
            raise
        os.chmod(tmp, 0o666 & ~_umask())  # again: some writers (safetensors) replace the file with a 0600 one
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def disk_full(folder: Path, below: int = 2**20) -> bool:
    """Whether the filesystem of `folder` has less than `below` bytes left for this user."""
    try:
        st = os.statvfs(folder)
    except OSError:
        return False
    return st.f_bavail * st.f_frsize < below


def require_space(path: Path, nbytes: int) -> None:
    """Raise ENOSPC naming `path` before writing it when its filesystem has less than nbytes (+1
    MiB) left: some writers (h5py) fail half-way on a full disk with errors that name no file."""
    if disk_full(Path(path).parent, nbytes + 2**20):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))


def describe_os_error(e: OSError, hint: str | None = None) -> str:
    """One line for an OSError of a run: the file, what happened, what to do."""
    where = f"{e.filename}: " if e.filename else ""
    what = os.strerror(e.errno) if e.errno else (e.strerror or str(e)).splitlines()[0]  # h5py's spans lines
    if e.errno == errno.ENOSPC or e.errno == errno.EDQUOT:
        todo = "free some space" + (f", then continue with `{hint}`" if hint else " and run it again")
    elif e.errno in (errno.EROFS, errno.EACCES, errno.EPERM):
        todo = "give an --out (or cache folder, $LIMODE_CACHE) you can write to"
    elif e.errno == errno.ENAMETOOLONG:
        todo = "use a shorter --out path"
    else:
        todo = f"continue with `{hint}` once it is fixed" if hint else "fix it and run again"
    return f"{where}{what}: {todo}"


def read_json(path: Path, hint: str = ""):
    """The JSON in `path`; a file that does not parse is a ValueError naming it (and `hint`)."""
    try:
        return json.loads(Path(path).read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: not valid JSON ({e}){hint}") from None


def write_json_atomic(path: Path, obj) -> None:
    with atomic_write(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1))


def check_output_file(path: Path, flag: str) -> None:
    """A file a command will write when its work is done (`--json PATH`): refused now, before the
    work, if it names a directory or its folder cannot be written."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path} is a directory; give a file path")
    folder = path.parent if str(path.parent) else Path(".")
    probe = folder
    while not probe.exists() and probe != probe.parent:
        probe = probe.parent
    if not probe.is_dir() or not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{flag} {path}: {probe} is not a writable folder")


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


DEVICES = ("cpu", "cuda", "auto")  # RunConfig.device


def resolve_device(name: str) -> torch.device:
    """The torch device that training runs on for the setting `name` (RunConfig.device,
    `--device`): "auto" is cuda when torch sees a GPU, else cpu; "cuda" without one is a
    one-line error naming the setting."""
    if name not in DEVICES:
        raise ValueError(f"RunConfig.device must be one of {', '.join(DEVICES)}, got {name!r}")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda" and not torch.cuda.is_available():
        build = "a CPU-only build" if torch.version.cuda is None else f"built for CUDA {torch.version.cuda}"
        raise ValueError(f"device=cuda (RunConfig.device, --device): torch {torch.__version__} ({build}) sees no "
                         f"CUDA device; use --device cpu, or auto (cuda where there is one)")
    return torch.device(name)


def to_device(value, device: torch.device):
    """`value` (a batch or a saved state: nested dicts, lists and tuples of tensors) with its
    tensors on `device`, copied without blocking the host. On the CPU `value` itself, untouched:
    training data is made on the CPU, so today's CPU path makes no copy."""
    if device.type == "cpu":
        return value
    if isinstance(value, torch.Tensor):
        return value.to(device, non_blocking=True)
    if isinstance(value, dict):
        return {k: to_device(v, device) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_device(v, device) for v in value)
    return value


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


# ------------------------------------------------------------------------------ worker processes
# what every pool worker imports, loaded once by the fork server (multiprocessing's "forkserver",
# Linux: a fresh single-threaded process that forks the workers), so a worker starts without
# importing torch and torch._dynamo (which the first optimiser loads) itself; nothing here imports
# MuJoCo or OpenGL, whose rendering backend is read from the environment when they are imported
_PRELOAD = ["limode._pool_server", "torch", "torch._dynamo", "limode.engine.run", "limode.eval.evaluator"]


def pool_context():
    """The multiprocessing context of limode's pools: a fork server on Linux (see _PRELOAD),
    `spawn` elsewhere (macOS and Windows, where forking a process that has imported torch is unsafe
    or impossible)."""
    import multiprocessing as mp
    import sys

    if not sys.platform.startswith("linux"):
        return mp.get_context("spawn")
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(_PRELOAD)
    return ctx


def _die_with(parent: int) -> None:
    """SIGKILL this process as soon as process `parent` exits (SIGKILL included): a thread waits
    on a pidfd of it (Linux >= 5.3), or else polls it once a second. A pool worker's own parent is
    the fork server, which waits for its workers, so the kernel's parent-death signal alone
    would leave them running after the real parent died."""
    import select
    import signal
    import threading
    import time

    try:
        fd = os.pidfd_open(parent)
    except ProcessLookupError:  # it died already
        os._exit(1)
    except (AttributeError, OSError):  # no pidfds: poll
        fd = None

    def gone() -> bool:
        try:
            os.kill(parent, 0)
        except (ProcessLookupError, PermissionError):  # exited (its pid perhaps someone else's now)
            return True
        return False

    def watch():
        if fd is not None:
            poll = select.poll()  # any fd number, unlike select.select
            poll.register(fd, select.POLLIN)
            while not poll.poll():
                pass
        else:
            while not gone():
                time.sleep(1)
        os.kill(os.getpid(), signal.SIGKILL)

    threading.Thread(target=watch, name="limode-parent-watch", daemon=True).start()


def _pool_init(parent: int, environ: dict, mujoco_log: str | None, fn, args) -> None:
    """Every pool worker: leave Ctrl-C and SIGTERM to the parent (which stops the pool), take the
    parent's environment as it was when the pool was made (what is read from it from now on: the
    fork server's libraries, torch among them, were loaded under the environment of its own start,
    the first pool's), die with the parent (see _die_with; and by the kernel's parent-death signal
    when its own parent, the fork server, dies), send MuJoCo's warnings where the parent's go,
    then the pool's own initializer."""
    import signal
    import sys

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a process group's SIGTERM: the parent stops the pool
    os.environ.clear()
    os.environ.update(environ)
    if sys.platform.startswith("linux"):
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    _die_with(parent)
    route_mujoco_log(mujoco_log)
    if fn is not None:
        fn(*args)


def spawn_pool(workers: int, initializer=None, initargs: tuple = ()):
    """A ProcessPoolExecutor of fresh workers (`pool_context`: on Linux forked by a fork server that
    has imported torch and limode, not by this process, whose threads and state they do not share)
    that die with this process (see _pool_init)."""
    import concurrent.futures as cf

    return cf.ProcessPoolExecutor(workers, mp_context=pool_context(), initializer=_pool_init,
                                  initargs=(os.getpid(), dict(os.environ), _MUJOCO_LOG[0], initializer, initargs))


def stop_pool(pool) -> None:
    """Stop a pool now: queued work cancelled, running workers killed (shutdown alone waits for them)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:
        if p.is_alive():
            p.kill()
    for p in procs:
        p.join(10)
    # let the pool's manager thread finish tearing down: if it still runs at interpreter exit,
    # concurrent.futures' exit hook races it on a closing pipe and prints a traceback (EBADF)
    manager = getattr(pool, "_executor_manager_thread", None)
    if manager is not None and manager.is_alive():
        manager.join(10)


class worker_pool:
    """`with worker_pool(n) as pool:` a spawn_pool that is shut down normally at the end of the
    block and stopped at once (workers killed) when the block raises, Ctrl-C included."""

    def __init__(self, workers: int, initializer=None, initargs: tuple = ()):
        self.pool = spawn_pool(workers, initializer, initargs)

    def __enter__(self):
        return self.pool

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.pool.shutdown()
        else:
            stop_pool(self.pool)
        return False


_MUJOCO_LOG: list = [None]  # where this process sends MuJoCo's warnings (None: stderr)


def route_mujoco_log(path: str | Path | None) -> None:
    """Send MuJoCo's warnings to `path` (appended), or to stderr when None, instead of its default
    of printing them and writing MUJOCO_LOG.TXT into the working directory. Worker pools made
    afterwards (spawn_pool) do the same."""
    _MUJOCO_LOG[0] = str(path) if path is not None else None
    try:
        import mujoco
    except ImportError:
        return

    def warn(msg: str) -> None:
        if _MUJOCO_LOG[0] is None:
            import sys

            print(f"MuJoCo warning: {msg}", file=sys.stderr)
            return
        with open(_MUJOCO_LOG[0], "a") as f:
            f.write(f"{msg}\n")

    mujoco.set_mju_user_warning(warn)


# ------------------------------------------------------------------------------ state as tensors + JSON
# A resumable state (a learner's, a job's) as data, no pickled object: `pack(value, name, tensors)`
# turns nested values holding tensors into JSON, each tensor put into the flat dict `tensors` (saved
# as safetensors) under a name derived from `name`; `unpack` inverts it, dtypes and values exact.
# Packed: None, bool, int, float, str, tensors, lists, tuples (kept tuples), dicts with string keys.
def pack(value, name: str, tensors: dict[str, torch.Tensor]):
    """`value` as JSON, its tensors moved into `tensors` (each its own contiguous CPU copy)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, np.generic):  # a numpy scalar (np.int64, np.float32, np.bool_)
        return value.item()
    if isinstance(value, torch.Tensor):
        if name in tensors:
            raise ValueError(f"state: two tensors named {name!r}")
        tensors[name] = value.detach().cpu().contiguous().clone()
        return {"tensor": name}
    if isinstance(value, tuple):
        return {"tuple": [pack(v, f"{name}.{i}", tensors) for i, v in enumerate(value)]}
    if isinstance(value, list):
        return [pack(v, f"{name}.{i}", tensors) for i, v in enumerate(value)]
    if isinstance(value, dict):
        if not all(isinstance(k, str) for k in value):
            raise TypeError(f"state {name!r}: dict keys must be strings, got {sorted(map(repr, value))[:3]}")
        return {"dict": {k: pack(v, f"{name}.{k}", tensors) for k, v in value.items()}}
    raise TypeError(f"state {name!r}: cannot store a {type(value).__name__} (only tensors, numbers, "
                    f"strings, lists, tuples and dicts)")


def unpack(value, tensors: dict[str, torch.Tensor]):
    """The inverse of `pack`."""
    if isinstance(value, list):
        return [unpack(v, tensors) for v in value]
    if isinstance(value, dict):
        if "tensor" in value:
            if value["tensor"] not in tensors:
                raise ValueError(f"state: tensor {value['tensor']!r} is missing")
            return tensors[value["tensor"]]
        if "tuple" in value:
            return tuple(unpack(v, tensors) for v in value["tuple"])
        return {k: unpack(v, tensors) for k, v in value["dict"].items()}
    return value


# ------------------------------------------------------------------------------ RNG states as JSON
def generator_state(rng: np.random.Generator) -> dict:
    """A numpy Generator's state as JSON (its bit generator's name and state dict)."""
    return rng.bit_generator.state


def generator_from(state: dict) -> np.random.Generator:
    bits = getattr(np.random, state["bit_generator"])()
    bits.state = state
    return np.random.Generator(bits)


def legacy_numpy_state(state) -> list:
    """np.random.get_state() as JSON."""
    kind, keys, pos, has_gauss, cached = state
    return [kind, np.asarray(keys).tolist(), int(pos), int(has_gauss), float(cached)]


def legacy_numpy_from(state: list) -> tuple:
    kind, keys, pos, has_gauss, cached = state
    return kind, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached


def python_random_state(state) -> list:
    """random.getstate() as JSON."""
    version, internal, gauss = state
    return [version, list(internal), gauss]


def python_random_from(state: list) -> tuple:
    version, internal, gauss = state
    return version, tuple(internal), gauss
