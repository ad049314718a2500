"""A run directory: what `limode run` and `limode lifelong` write, and how a stopped run resumes.

    DIR/run.json                        the command, its options and resolved config (written first)
    DIR/.lock                           held (flock) by the process running or resuming the run
    DIR/log.jsonl                       one JSON line per epoch, evaluation, task and job
    DIR/mujoco.log                      the simulator's warnings (not MUJOCO_LOG.TXT in the cwd)
    DIR/pretrain/<backbone>-seed<s>/    stage-1 checkpoints (config.json written last: complete ones are reused)
    DIR/state/<method>-seed<s>/         a lifelong job's state after its last finished task: state.json
                                        ("schema": 1) and tensors.safetensors, no pickle (`save_state`;
                                        an old run's state/<method>-seed<s>.pt pickle is still read)
    DIR/records/<method>-seed<s>.json   a finished job's record (its state file is then removed)
    DIR/<method>/seed<s>/               final checkpoints;  DIR/results.json, DIR/heatmap_*.png

Every file is written atomically, so a run killed at any moment (SIGKILL included) leaves each
file whole or absent, and `--resume DIR` continues from the last finished (seed, method, task).
"""
from __future__ import annotations

import fcntl
import json
import os
import pickle
import time
import types
from pathlib import Path

import torch

from limode.utils import (_umask, atomic_write, generator_state, legacy_numpy_state, pack, python_random_state, read_json,
                          unpack, write_json_atomic)

RUN_FILE = "run.json"


LOCK_FILE = ".lock"
_HELD: dict[str, int] = {}  # run directory -> the fd of its lock, held by this process


def _check_out(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file; a run needs a directory")


def lock(out: Path) -> bool:
    """Take the run directory's lock for this process (until `unlock` or the process ends); a
    directory another live process holds is refused, naming its pid. Returns whether this call
    created the lock file. A lock is an flock: a killed process releases it."""
    out = Path(out)
    key = str(out.resolve())
    if key in _HELD:
        if (out / LOCK_FILE).exists():
            return False
        os.close(_HELD.pop(key))  # the directory was removed under this process: lock it anew
    out.mkdir(parents=True, exist_ok=True)
    path = out / LOCK_FILE
    created = not path.exists()
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        pid = os.read(fd, 32).decode(errors="replace").strip() or "?"
        os.close(fd)
        raise ValueError(f"{out} is in use by a running limode process (pid {pid}); wait for it to end, or stop "
                         f"it and then resume") from None
    try:
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode())
    except OSError as e:  # a full disk: no empty lock left behind, and the error names the lock file
        path.unlink(missing_ok=True)  # still held (flock): no other process is inside this lock
        os.close(fd)
        raise OSError(e.errno, e.strerror or str(e), str(path)) from None
    _HELD[key] = fd
    return created


def unlock(out: Path, remove: bool = False) -> None:
    fd = _HELD.pop(str(Path(out).resolve()), None)
    if fd is not None:
        if remove:
            (Path(out) / LOCK_FILE).unlink(missing_ok=True)
        os.close(fd)


def start_run(out: Path, command: str, config: dict, options: dict) -> None:
    """Lay out `out` for a new run: run.json before any work. Refuses a file, a directory that
    holds a run (finished or not: --resume continues it) and a non-empty directory without one."""
    out = Path(out)
    _check_out(out)
    existed = out.exists()

    def leave_as_found() -> None:
        if not existed:
            try:
                out.rmdir()
            except OSError:  # another process wrote into it meanwhile: leave it
                pass

    try:
        created = lock(out)  # before the checks: two processes started at once cannot both pass them
    except OSError:  # a full disk (lock removes its file): no empty directory left either
        leave_as_found()
        raise
    try:
        spec_path = out / RUN_FILE
        if spec_path.exists():
            state = "a finished" if (out / "results.json").exists() else "an unfinished"
            raise ValueError(f"--out {out} already holds {state} run ({spec_path}); continue it with "
                             f"`limode {command} --resume {out}`, or choose another --out")
        if any(p.name != LOCK_FILE for p in out.iterdir()):
            raise ValueError(f"--out {out} is not empty and holds no limode run ({RUN_FILE}); choose a new or empty "
                             f"directory (nothing in it is overwritten)")
    except ValueError:
        unlock(out, remove=created)  # leave a refused directory as it was
        leave_as_found()
        raise
    write_json_atomic(spec_path, {"command": command, "options": options, "config": config})
    log_event(out, "start", command=command)


def is_checkpoint(directory: Path) -> bool:
    """Whether `directory` holds a saved policy (config.json and its weights)."""
    return (Path(directory) / "config.json").exists() and (Path(directory) / "model.safetensors").exists()


def check_pretrained(root: Path, needed: list[tuple[str, int]]) -> None:
    """`--pretrained ROOT` must be a run directory whose pretrain/ holds a checkpoint of every
    (backbone, seed) in `needed`; otherwise an error that says what was found there."""
    root = Path(root)
    if not root.is_dir():
        raise ValueError(f"--pretrained {root}: no such directory (give the directory of an earlier run, the one "
                         f"holding pretrain/)")
    if is_checkpoint(root):
        raise ValueError(f"--pretrained {root}: that is a checkpoint directory; give the run directory that holds "
                         f"pretrain/<backbone>-seed<s> (e.g. {root.parent.parent if root.parent.name == 'pretrain' else 'RUN'})")
    have = sorted(p.name for p in (root / "pretrain").glob("*-seed*") if is_checkpoint(p))
    missing = [f"{b}-seed{s}" for b, s in needed if f"{b}-seed{s}" not in have]
    if missing:
        found = f"it holds {', '.join(have)}" if have else "it holds no pre-trained checkpoint"
        raise ValueError(f"--pretrained {root}: {root / 'pretrain'} lacks {', '.join(missing)}, which this run's "
                         f"methods and seeds need ({found}); drop --pretrained to pre-train them")


def read_run(out: Path, command: str) -> tuple[dict, dict]:
    """(config dict, options) of the run in `out`, for --resume."""
    out = Path(out)
    _check_out(out)
    spec_path = out / RUN_FILE
    if not spec_path.exists():
        raise ValueError(f"--resume {out}: no {RUN_FILE} there, so no run to continue "
                         f"(start one with `limode {command} --out {out}`)")
    try:
        spec = json.loads(spec_path.read_text())
        stored, cfg, opts = spec["command"], spec["config"], spec["options"]
    except (json.JSONDecodeError, KeyError, TypeError) as e:
        raise ValueError(f"{spec_path}: not a limode run file ({type(e).__name__}: {e})") from None
    if stored != command:
        raise ValueError(f"--resume {out}: that directory holds a `limode {stored}` run; "
                         f"continue it with `limode {stored} --resume {out}`")
    return cfg, opts


def resumed_config(out: Path, command: str):
    """(RunConfig, options) of the run in `out` that `limode COMMAND --resume` continues."""
    from limode.config import RunConfig

    d, options = read_run(out, command)
    try:
        return RunConfig.from_dict(d), options
    except (TypeError, ValueError) as e:
        raise ValueError(f"{Path(out) / RUN_FILE}: bad config ({e})") from None


def check_resumed(out: Path, command: str, config: dict) -> None:
    """A resumed run must have the configuration it started with, and no live process on it."""
    stored, _ = read_run(out, command)
    config, stored = without_later_defaults(json.loads(json.dumps(config))), without_later_defaults(stored)
    if config != stored:
        diff = sorted(k for k in set(stored) | set(config) if config.get(k) != stored.get(k))
        raise ValueError(f"{Path(out) / RUN_FILE}: the run was started with other settings ({', '.join(diff)} "
                         f"differ), or by another limode version that wrote them differently; resume it with its "
                         f"own settings (`limode {command} --resume {out}`) at the limode commit that started it")
    lock(out)  # before the temporaries below are deleted: a live run may own them
    import shutil

    for tmp in sorted(Path(out).rglob(".*.tmp"), key=lambda p: -len(p.parts)):  # a killed session's
        if tmp.is_dir():  # half-written temporaries (atomic_write; save_state's directories)
            shutil.rmtree(tmp)
        elif tmp.exists():
            tmp.unlink()
    log_event(out, "resume", command=command)


def log_event(out: Path | None, event: str, **fields) -> None:
    """Append one line to out/log.jsonl (one write on an O_APPEND file: lines of parallel jobs
    do not interleave). No-op without a run directory."""
    if out is None:
        return
    path = Path(out) / "log.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    line = json.dumps({"time": round(time.time(), 3), "event": event, **fields}) + "\n"
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o666)
    try:
        os.write(fd, line.encode())
    finally:
        os.close(fd)


def earlier_wall_s(out: Path) -> float:
    """Seconds the run's earlier sessions took, from log.jsonl: each from its "start" or
    "resume" event to its last event before the next "resume" (the last one, this session's own
    "resume", is not counted). A session killed between events loses the time after its last."""
    path = Path(out) / "log.jsonl"
    if not path.exists():
        return 0.0
    sessions: list[list[float]] = []
    for line in path.read_text().splitlines():
        try:
            ev = json.loads(line)
            t, kind = float(ev["time"]), ev["event"]
        except (json.JSONDecodeError, KeyError, TypeError, ValueError):
            continue  # a line cut by a kill
        if kind in ("start", "resume") or not sessions:
            sessions.append([t, t])
        else:
            sessions[-1][1] = t
    return sum(end - begin for begin, end in sessions[:-1])


def job_name(method: str, seed: int) -> str:
    return f"{method}-seed{seed}"


STATE_SCHEMA = 1  # the layout of a job's state directory (state.json "schema")
STATE_JSON, STATE_TENSORS = "state.json", "tensors.safetensors"


def state_path(out: Path, method: str, seed: int) -> Path:
    """The job's state directory: state.json (schema, the JSON part) and tensors.safetensors."""
    return Path(out) / "state" / job_name(method, seed)


def record_path(out: Path, method: str, seed: int) -> Path:
    return Path(out) / "records" / f"{job_name(method, seed)}.json"


def legacy_state_path(out: Path, method: str, seed: int) -> Path:
    """Where runs made before the schema-1 state kept a job's state: one pickle (still read)."""
    return Path(out) / "state" / f"{job_name(method, seed)}.pt"


def _old_dir(path: Path) -> Path:
    return path.parent / f".{path.name}.old"


def find_state(out: Path, method: str, seed: int) -> Path | None:
    """The job's saved state, if any: its state directory; else the one a kill between the two
    renames of `save_state` left aside (complete, one task older); else an old run's pickle."""
    path = state_path(out, method, seed)
    for p in (path, _old_dir(path)):
        if (p / STATE_JSON).exists():
            return p
    legacy = legacy_state_path(out, method, seed)
    return legacy if legacy.exists() else None


def save_state(path: Path, state: dict) -> None:
    """A job's state as the directory `path`: its tensors (a flat name -> tensor dict, nested
    values packed by `limode.utils.pack`) in tensors.safetensors, the rest in state.json with
    "schema": STATE_SCHEMA; no pickled object. Written whole into a temporary sibling, then
    renamed into place (the previous state set aside first, then removed), so a kill at any
    moment leaves a complete state (`find_state`). An old run's pickle of the job goes with it."""
    import shutil
    import tempfile

    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors: dict = {}
    doc = {"schema": STATE_SCHEMA, **{k: pack(v, k, tensors) for k, v in state.items()}}
    blob = json.dumps(doc)  # before anything is written: a value JSON cannot hold fails here
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's is 0700
        with atomic_write(tmp / STATE_TENSORS) as f:
            save_file(tensors, str(f), metadata={"schema": str(STATE_SCHEMA)})
        with atomic_write(tmp / STATE_JSON) as f:
            f.write_text(blob)
        old = _old_dir(path)
        if path.exists():
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
    fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(fd)  # the renames themselves
    finally:
        os.close(fd)
    shutil.rmtree(_old_dir(path), ignore_errors=True)
    legacy = path.parent / f"{path.name}.pt"
    if legacy.exists():
        legacy.unlink()


def load_state(path: Path) -> dict:
    """The state `save_state` wrote in the directory `path`, as it was given (tensors exact); or
    from an old run's pickle (`legacy_state_path`: the learner object, its RNG objects), the same
    values: the learner as its `state_dict()`, the RNG states as JSON."""
    path = Path(path)
    hint = "; delete it to redo that job from its first task"
    if path.suffix == ".pt":
        return _legacy_state(path, hint)
    from safetensors.torch import load_file

    doc = read_json(path / STATE_JSON, hint)
    if not isinstance(doc, dict) or doc.get("schema") != STATE_SCHEMA:
        got = doc.get("schema") if isinstance(doc, dict) else None
        raise ValueError(f"{path / STATE_JSON}: resume state of schema {got!r}, this limode reads schema "
                         f"{STATE_SCHEMA} (resume it with the limode version that wrote it{hint})")
    try:
        tensors = load_file(str(path / STATE_TENSORS))
    except Exception as e:  # safetensors raises its own error types
        raise ValueError(f"{path / STATE_TENSORS}: unreadable resume state ({type(e).__name__}: {e}){hint}") from None
    try:
        return {k: unpack(v, tensors) for k, v in doc.items() if k != "schema"}
    except (ValueError, KeyError, TypeError) as e:
        raise ValueError(f"{path}: damaged resume state ({type(e).__name__}: {e}){hint}") from None


# modules renamed since old runs pickled their learners (the pickle names each object's module)
_MOVED_MODULES = {"limode.settings": "limode.sections"}


class _MovedModulesUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        return super().find_class(_MOVED_MODULES.get(module, module), name)


def _legacy_pickle_module():
    mod = types.ModuleType("limode_legacy_pickle")
    mod.__dict__.update({k: getattr(pickle, k) for k in dir(pickle) if not k.startswith("__")})
    mod.Unpickler = _MovedModulesUnpickler
    return mod


def _legacy_state(path: Path, hint: str) -> dict:
    """An old run's pickled state (torch.save of the learner object and RNG objects) as the values
    `save_state` takes. Only a run directory's own file is loaded (a pickle runs code)."""
    try:
        st = torch.load(path, weights_only=False, pickle_module=_legacy_pickle_module())
        return {**st, "learner": st["learner"].state_dict(), "rng": generator_state(st["rng"]),
                "numpy_rng": legacy_numpy_state(st["numpy_rng"]), "python_rng": python_random_state(st["python_rng"])}
    except Exception as e:  # a pickle error names no file
        raise ValueError(f"{path}: unreadable resume state ({type(e).__name__}: {e}){hint}") from None


_IDENTITY: dict = {}  # (path, size, mtime) -> content hash of a checkpoint's files


def checkpoint_identity(directory: Path) -> str:
    """A hash of a checkpoint's contents (config.json and model.safetensors), not of where it lies:
    a run directory that is moved or copied keeps its jobs' fingerprints."""
    import hashlib

    h = hashlib.sha256()
    for name in ("config.json", "model.safetensors"):
        path = Path(directory) / name
        st = path.stat()
        key = (str(path.resolve()), st.st_size, st.st_mtime_ns)
        if key not in _IDENTITY:
            _IDENTITY[key] = hashlib.sha256(path.read_bytes()).hexdigest()
        h.update(_IDENTITY[key].encode())
    return h.hexdigest()[:16]


# settings added after runs were made, with their default (the behaviour those runs had): at that
# default they are left out of a job's fingerprint
# (a path of keys into the config dict, the field last)
LATER_FIELDS = {("policy", "frozen_vision"): False, ("data", "heldout_demos"): 0,
                ("learners", "limode_plus", "expert_init"): "zero",
                ("learners", "limode_plus", "expert_lr_ratio"): 1.0,
                ("learners", "limode_plus", "new_share"): 0.5,
                ("learners", "limode_plus", "replay_new_weight"): 1.0,
                ("learners", "limode_plus", "replay_anchor"): 0.0,
                ("learners", "limode_plus", "replay_check_episodes"): 5,
                ("learners", "limode_plus", "replay_check_every"): 4, ("device",): "cpu"}


def without_later_defaults(config: dict) -> dict:
    """A config dict less the LATER_FIELDS at their defaults: so a run made before such a field
    existed compares (and fingerprints) equal to the same run made now."""
    def drop(d: dict, path: tuple, default) -> dict:
        key, rest = path[0], path[1:]
        if not rest:
            return {k: v for k, v in d.items() if k != key} if d.get(key, default) == default else d
        if not isinstance(d.get(key), dict):
            return d
        return {**d, key: drop(d[key], rest, default)}

    out = dict(config)
    for path, default in LATER_FIELDS.items():
        out = drop(out, path, default)
    return out


def job_fingerprint(config: dict, method: str, seed: int, tasks, pretrained) -> str:
    """What a job's saved state and record depend on: the run's settings (less those that do not
    change results: the method list, processes, threads), method, seed,
    tasks and the backbone's contents."""
    import hashlib

    keep = {k: v for k, v in without_later_defaults(config).items() if k not in ("methods", "jobs", "threads", "name")}
    keep["eval"] = {k: v for k, v in keep.get("eval", {}).items() if k != "workers"}
    blob = json.dumps({"config": keep, "method": method, "seed": seed, "tasks": list(tasks),
                       "pretrained": checkpoint_identity(pretrained) if pretrained is not None else None},
                      sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def check_fingerprint(path: Path, have: str | None, want: str) -> None:
    if have != want:
        raise ValueError(f"{path} was saved by a job with other settings (tasks, config or backbone); delete it "
                         f"to redo that job, or use another output directory")


def _expect(path: Path, where: str, value, kind: type, what: str, hint: str = "") -> None:
    if not isinstance(value, kind):
        got = "nothing" if value is None else f"{type(value).__name__} {json.dumps(value)[:60]}"
        raise ValueError(f"{path}: {where}: expected {what}, got {got}{hint}")


def _check_job(path: Path, rec, where: str, hint: str = "") -> None:
    """The keys every reader of a job's (or method's) record relies on."""
    _expect(path, where or "the file", rec, dict, "a JSON object (a job record)", hint)
    pre = f"{where}." if where else ""
    for key, kind, what in (("tasks", list, "a list of task names"), ("success_matrix", list, "a list of rows"),
                            ("curves", list, "a list of success curves"),
                            ("metrics", dict, "an object with fwt, nbt, auc")):
        _expect(path, pre + key, rec.get(key), kind, what, hint)
    for m in ("fwt", "nbt", "auc"):
        _expect(path, f"{pre}metrics.{m}", rec["metrics"].get(m), (int, float), "a number", hint)
    if len(rec["success_matrix"]) != len(rec["tasks"]):
        raise ValueError(f"{path}: {pre}success_matrix has {len(rec['success_matrix'])} rows for "
                         f"{len(rec['tasks'])} tasks{hint}")


def read_results(path: Path) -> dict:
    """A run's results.json, checked: every key the report, ablations and sweeps read; errors name
    the file and the key."""
    path = Path(path)
    res = read_json(path)
    _expect(path, "the file", res, dict, "a JSON object (limode results)")
    _expect(path, "methods", res.get("methods"), dict, "an object of method records")
    if not res["methods"]:
        raise ValueError(f"{path}: 'methods' is empty: no finished method to read")
    for m, rec in res["methods"].items():
        _check_job(path, rec, f"methods.{m}")
        _expect(path, f"methods.{m}.per_seed", rec.get("per_seed"), list, "a list of per-seed records")
        for i, r in enumerate(rec["per_seed"]):
            _expect(path, f"methods.{m}.per_seed[{i}]", r, dict, "a JSON object")
            _expect(path, f"methods.{m}.per_seed[{i}].metrics", r.get("metrics"), dict, "an object with fwt, nbt, auc")
            for key in ("success_matrix", "curves"):
                _expect(path, f"methods.{m}.per_seed[{i}].{key}", r.get(key), list, "a list")
    return res


def read_record(out: Path, method: str, seed: int, fingerprint: str | None = None) -> dict | None:
    """The finished job's record, or None; with `fingerprint`, one saved with other settings is refused."""
    path = record_path(out, method, seed)
    if not path.exists():
        return None
    hint = "; delete it to redo that job"
    rec = read_json(path, hint)
    _check_job(path, rec, "", hint)
    have = rec.pop("fingerprint", None)
    if fingerprint is not None:
        check_fingerprint(path, have, fingerprint)
    return rec


def write_record(out: Path, method: str, seed: int, record: dict, fingerprint: str | None = None) -> None:
    write_json_atomic(record_path(out, method, seed), {**record, "fingerprint": fingerprint})
    import shutil

    for state in (state_path(out, method, seed), _old_dir(state_path(out, method, seed))):
        if state.exists():
            shutil.rmtree(state)
    legacy_state_path(out, method, seed).unlink(missing_ok=True)
