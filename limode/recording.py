"""Scripted-expert demonstrations: fresh seeded layouts, successes only, one hdf5 file per task.

Generation is resumable (a task whose file already holds >= n demos is skipped) and runs in
fresh worker processes (`limode.utils.spawn_pool`: forked by a fork server that holds no EGL or
MuJoCo state, which do not survive a fork).
"""
from __future__ import annotations

import concurrent.futures as cf
import errno
import os
import time
from pathlib import Path

import numpy as np

from limode.data.hdf5 import Demos, Episode, attrs_by_limode, count_demos, recorded_by_limode, write_demos
from limode.utils import cache_dir, disk_full, worker_pool


class ExpertFailed(RuntimeError):
    """The scripted expert solved none of its episodes of a task (the only reason a task may be
    left out of pre-training; a worker that dies or a write that fails is an error)."""


def demo_path(data_dir: str | Path | None, bench, task: str, obs_mode: str, image_size: int,
              action_noise: float) -> Path:
    """An explicit data_dir is used as given (official datasets too); the cache splits by obs mode
    and by the recording's action noise (demos with and without it are different datasets), the
    resolved one (`resolve_noise`)."""
    if data_dir:
        return bench.find_demo_file(Path(data_dir), task)
    sub = "state" if obs_mode == "state" else f"image{image_size}"
    if action_noise > 0:
        sub += f"-noise{action_noise:g}"
    return cache_dir() / "demos" / bench.name / sub / bench.demo_filename(task)


def resolve_noise(bench, action_noise: float | None) -> float:
    """The action noise demos are recorded with: `data.action_noise`, or for None the benchmark's
    `demo_action_noise` (0.1 on LIBERO and on Meta-World). The one place that default is read:
    recording, the cache's paths and a pre-training's settings all resolve it here."""
    noise = bench.demo_action_noise if action_noise is None else float(action_noise)
    if noise < 0:
        raise ValueError(f"data.action_noise must be >= 0, got {noise}")
    return noise


def record_task(benchmark_name: str, task: str, n: int, path: str, obs_mode: str = "state",
                image_size: int = 64, extra_steps: int = 5, max_attempts_factor: int = 3,
                action_noise: float = 0.0) -> dict:
    """Run the expert on successive demo seeds until `n` successes (or give up); write `path`.

    action_noise > 0 records DART-style (Laskey et al., 2017): the env executes the expert's action
    plus Gaussian noise of that std on the pose dimensions (not the gripper), the file keeps the
    expert's clean action as the label. The closed-loop expert then corrects the perturbation, so
    the demos show how to get back on track, which plain scripted demos never do (docs/results.md
    has what it changed). `action_noise` is the noise itself, 0 (clean) unless given: this worker
    does not apply the benchmark's default, `ensure_demos` resolves it (`resolve_noise`)."""
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(benchmark_name)
    t0 = time.time()
    env = bench.make_env(task, obs_mode, image_size)
    expert = bench.expert(task)
    has_state = hasattr(env, "sim_state")
    episodes, attempts = [], 0
    while len(episodes) < n and attempts < max_attempts_factor * n:
        seed = bench.demo_seed(task, attempts)
        attempts += 1
        obs = env.reset(seed)
        rng = np.random.default_rng(seed)
        frames, actions, states, hold = [], [], [], None
        for _ in range(bench.max_steps(task)):
            a = expert(env)
            frames.append(obs)
            actions.append(a)
            if has_state:
                states.append(env.sim_state())
            if action_noise > 0:
                a = a.copy()
                a[:-1] = np.clip(a[:-1] + action_noise * rng.standard_normal(len(a) - 1), -1.0, 1.0)
            obs, success = env.step(a)
            if success and hold is None:
                hold = extra_steps
            if hold is not None:
                if hold == 0:
                    break
                hold -= 1
        if hold is not None:  # keep successful episodes only
            stacked = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
            episodes.append(Episode(stacked, np.asarray(actions, dtype=np.float32),
                                    np.stack(states) if has_state else None))
    env.close()
    info = {"task": task, "kept": len(episodes), "attempts": attempts, "success_rate": len(episodes) / attempts,
            "steps": int(sum(len(e) for e in episodes)), "seconds": round(time.time() - t0, 1)}
    if not episodes:
        raise ExpertFailed(f"the scripted expert solved none of {attempts} episodes of {task}")
    attrs = {**bench.file_attrs(task), "action_noise": float(action_noise)}
    write_demos(Path(path), Demos(task, bench.instruction(task), episodes), benchmark_name, attrs)
    return info


def ensure_demos(benchmark_name: str, tasks, n: int, data_dir=None, obs_mode: str = "state", image_size: int = 64,
                 extra_steps: int = 5, workers: int = 2, progress=None, strict: bool = True,
                 action_noise: float | None = None, writable: bool = False) -> dict[str, Path]:
    """Make sure a demo file with >= n episodes exists per task (resumable); returns task -> path.

    strict=False reports a task the expert cannot solve through `progress` (with an "error" entry)
    and leaves it out of the result instead of raising. A user's `data_dir` is input, read as it
    is: demos are recorded into it only when `writable` (`limode demos --out DIR`, where the user
    asks for exactly that); otherwise a task it lacks is an error naming the folder.
    """
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(benchmark_name)
    noise = resolve_noise(bench, action_noise)
    paths, todo, absent = plan_demos(bench, tasks, n, data_dir, obs_mode, image_size, noise, strict, writable)
    for t in absent:  # pre-training leaves out, and names, the base tasks the folder has no demos of
        if progress is not None:
            progress({"task": t, "kept": 0, "attempts": 0, "success_rate": 0.0, "steps": 0,
                      "error": f"no demos of it in --data-dir {Path(data_dir)}"})
    if todo:
        workers = bench.max_workers(max(1, min(workers, len(todo))))
        with worker_pool(workers) as pool:
            futs = {pool.submit(record_task, benchmark_name, t, n, str(paths[t]), obs_mode, image_size, extra_steps,
                                action_noise=noise): t
                    for t in todo}
            for fut in cf.as_completed(futs):
                try:
                    info = fut.result()
                except cf.process.BrokenProcessPool:
                    if disk_full(paths[futs[fut]].parent):  # h5py can crash its process on a full disk
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(paths[futs[fut]])) from None
                    raise ValueError(f"the worker recording demos of {futs[fut]} died (out of memory, or killed): "
                                     f"nothing was written for it ({paths[futs[fut]]}); run the command again") from None
                except (ExpertFailed, NotImplementedError) as e:
                    if strict:
                        raise
                    info = {"task": futs[fut], "kept": 0, "attempts": 0, "success_rate": 0.0, "steps": 0,
                            "error": str(e)}
                    paths.pop(futs[fut])
                if progress is not None:
                    progress(info)
    return paths


def plan_demos(bench, tasks, n: int, data_dir, obs_mode: str, image_size: int, noise: float, strict: bool = True,
               writable: bool = False) -> tuple[dict[str, Path], list[str], list[str]]:
    """What `ensure_demos` will do, read only: (task -> file, the tasks to record, the tasks a
    user's folder lacks and pre-training leaves out); raises on what it would refuse (a folder
    without the demos asked for, a file of another action noise, one limode did not record and
    would have to replace). A run calls it before laying out its directory."""
    paths = {t: demo_path(data_dir, bench, t, obs_mode, image_size, noise) for t in tasks}
    user = bool(data_dir)  # a user's folder (else limode's cache)
    for t, p in paths.items():
        _check_file(bench, t, p, noise, user=user)
    todo = [t for t, p in paths.items() if count_demos(p) < n]
    absent: list[str] = []
    if user and todo and not writable:
        folder = Path(data_dir)
        hint = (f"; a --data-dir is read, never written into: record demos with `limode demos --out DIR` and this "
                f"run's --preset, --obs-mode and --set data.* settings, or drop --data-dir to use limode's cache")
        if not folder.is_dir() or not any(folder.rglob("*.hdf5")):
            raise ValueError(f"--data-dir {folder}: it holds no hdf5 demo files and is not a LeRobot dataset "
                             f"(no meta/info.json){hint}")
        absent = [t for t in todo if not paths[t].exists()]
        if strict or len(absent) < len(todo):  # a file with too few demos is never just skipped
            raise ValueError(f"--data-dir {folder}: it lacks {n} demos of {', '.join(todo)}{hint}")
        for t in absent:
            paths.pop(t)
        todo = []
    if user:  # files limode did not write are never replaced
        for t in todo:
            p = paths[t]
            if p.exists() and not recorded_by_limode(p):
                c = count_demos(p)
                fix = (f"ask for {c} (data.demos_per_task, or `limode demos --demos-per-task`) to use it, or "
                       if c else "")
                raise ValueError(f"{p} holds {c} demos, fewer than the {n} asked for, and limode did not record it, "
                                 f"so it is not replaced: {fix}give a --data-dir without it to record new demos")
    return paths, todo, absent


def _check_file(bench, task: str, path: Path, noise: float, user: bool) -> None:
    """An existing demo file, its attributes read once. One recorded with another action noise is a
    different dataset: say so rather than train on it (files without the attribute, e.g. the
    official ones, pass). One an earlier limode recorded that the benchmark no longer trusts
    (`stale_demos`) is an error naming it, never silently reused or replaced. An unreadable file in
    a user's folder is an error; in the cache it is recorded again."""
    if not Path(path).exists():
        return
    import h5py

    try:
        f = h5py.File(path, "r")
    except OSError as e:
        if user:
            raise ValueError(f"{path}: not a readable hdf5 file ({e}); it is left as it is: move it away, or "
                             f"give another --data-dir") from None
        return
    with f:
        attrs = dict(f["data"].attrs) if "data" in f else {}
    have = attrs.get("action_noise")
    if have is not None and abs(float(have) - noise) > 1e-9:
        raise ValueError(f"{path}: data.attrs['action_noise'] is {float(have):g}, this run expects {noise:g} "
                         f"(set data.action_noise={float(have):g} to use the file, or another --data-dir)")
    why = bench.stale_demos(task, attrs) if attrs_by_limode(attrs) else None
    if why:
        raise ValueError(f"{path}: {why}; delete it to record it again")


def load_task_demos(bench, paths: dict[str, Path], obs_mode: str, image_size: int,
                    n: int | None = None) -> dict[str, Demos]:
    """Read every task's file into the policy's observation layout (first n demos)."""
    out = {}
    for task, p in paths.items():
        d = bench.read_demos(Path(p), obs_mode, image_size)
        if n is not None:
            d.episodes = d.episodes[:n]
        out[task] = d
    return out


def record_demos(cfg, benchmark: str, tasks=None, split: str | None = None, n: int = 50, out=None,
                 fmt: str = "hdf5", image_size: int | None = None, action_noise: float | None = None) -> dict:
    """`limode demos`: record `n` demonstrations per task of `benchmark` with its scripted expert.
    `tasks`: names or indices into `split` (default: the whole split, the benchmark's default
    one); `out`: a folder for the hdf5 files (default: the run config's data dir or limode's
    cache) or, with fmt "lerobot", a new folder for one LeRobotDataset. Returns the per-task rows
    (kept / attempts / expert success, or the expert's error), the files and where they went;
    a task without demonstrations is an error after the others are done."""
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(benchmark)
    split = split or bench.default_split
    suite = bench.split(split)

    def pick(t: str) -> str:  # a task name, or its index in the split
        if not t.isdigit():
            return t
        if int(t) >= len(suite):
            raise ValueError(f"--tasks {t}: split {split!r} has {len(suite)} tasks (indices 0-{len(suite) - 1})")
        return suite[int(t)]

    tasks = tuple(pick(t) for t in tasks) if tasks else tuple(suite)
    for t in tasks:
        bench.check_task(t)
    same = cfg.benchmark == bench.name  # a preset of another benchmark: its image size and noise do not apply
    image_size = image_size or (cfg.policy.image_size if same else bench.default_image_size)
    if action_noise is None and same:
        action_noise = cfg.data.action_noise
    lerobot = fmt == "lerobot"
    if lerobot:
        from limode.data.lerobot import is_lerobot

        if not out:
            raise ValueError("--format lerobot needs --out DIR (a new folder for the dataset)")
        if Path(out).exists() and any(Path(out).iterdir()):
            raise ValueError(f"--out {out} is not empty" + (" (it holds a LeRobot dataset)" if is_lerobot(out)
                                                            else "") + "; nothing in it is overwritten")
    t0, rows = time.time(), []
    paths = ensure_demos(bench.name, tasks, n, (None if lerobot else out) or cfg.data.data_dir, cfg.policy.obs_mode,
                         image_size, cfg.data.extra_steps, cfg.eval.workers, progress=rows.append, strict=False,
                         action_noise=action_noise, writable=True)
    where = str(Path(next(iter(paths.values()))).parent) if paths else "-"
    if lerobot and paths:
        from limode.data.lerobot import write_lerobot

        demos = load_task_demos(bench, paths, cfg.policy.obs_mode, image_size, n)
        write_lerobot(out, demos, bench)
        where = f"{out} (LeRobotDataset v3.0, {sum(len(d.episodes) for d in demos.values())} episodes)"
    rows.sort(key=lambda r: tasks.index(r["task"]))
    return {"tasks": list(tasks), "rows": rows, "paths": {t: str(p) for t, p in paths.items()}, "where": where,
            "seconds": time.time() - t0}


def format_recording(summary: dict) -> str:
    """The table `limode demos` prints: one line per task, the expert's success, where the files are."""
    rows, tasks = summary["rows"], summary["tasks"]
    w = max(len(t) for t in tasks)
    lines = []
    for r in rows:
        if "error" in r:
            lines.append(f"{r['task']:<{w}} NOT SOLVED: {r['error']}")
        else:
            lines.append(f"{r['task']:<{w}} kept {r['kept']:>3}/{r['attempts']:<3} expert success {r['success_rate']:.2f}  "
                         f"{r['steps'] / max(1, r['kept']):.0f} steps/demo  "
                         f"{r['seconds'] / max(1, r['attempts']):.1f} s/episode")
    done = [r for r in rows if "error" not in r]
    if done:
        rate = sum(r["kept"] for r in done) / max(1, sum(r["attempts"] for r in rows))
        lines.append(f"expert success over the episodes run: {rate:.2f}")
    lines.append(f"{len(summary['paths'])}/{len(tasks)} demo files ready in {summary['where']} "
                 f"({summary['seconds']:.0f} s)")
    return "\n".join(lines)
