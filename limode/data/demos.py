"""Scripted-expert demonstrations: fresh seeded layouts, successes only, cached hdf5 per task."""
from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
from pathlib import Path

import numpy as np

from limode.data.hdf5 import Demos, Episode, count_demos, read_demos, write_demos
from limode.utils import cache_dir


def demo_path(data_dir: str | Path | None, benchmark: str, task: str, obs_mode: str, image_size: int) -> Path:
    root = Path(data_dir) if data_dir else cache_dir() / "demos" / benchmark
    sub = "state" if obs_mode == "state" else f"image{image_size}"
    return root / sub / f"{task}.hdf5"


def record_task(benchmark_name: str, task: str, n: int, path: str, obs_mode: str = "state",
                image_size: int = 64, extra_steps: int = 5, max_attempts_factor: int = 3) -> dict:
    """Run the expert on successive demo seeds until `n` successes (or give up); write `path`."""
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(benchmark_name)
    env = bench.make_env(task, obs_mode, image_size)
    expert = bench.expert(task)
    episodes, attempts = [], 0
    while len(episodes) < n and attempts < max_attempts_factor * n:
        seed = bench.demo_seed(task, attempts)
        attempts += 1
        obs = env.reset(seed)
        frames, actions, hold = [], [], None
        for _ in range(bench.max_episode_steps):
            a = expert(env)
            frames.append(obs)
            actions.append(a)
            obs, success = env.step(a)
            if success and hold is None:
                hold = extra_steps
            if hold is not None:
                if hold == 0:
                    break
                hold -= 1
        if hold is not None:  # keep successful episodes only
            stacked = {k: np.stack([f[k] for f in frames]) for k in frames[0]}
            episodes.append(Episode(stacked, np.asarray(actions, dtype=np.float32)))
    env.close()
    if not episodes:
        raise RuntimeError(f"the scripted expert solved none of {attempts} episodes of {task}")
    write_demos(Path(path), Demos(task, bench.instruction(task), episodes), benchmark_name)
    return {"task": task, "kept": len(episodes), "attempts": attempts,
            "success_rate": len(episodes) / attempts, "steps": int(sum(len(e) for e in episodes))}


def ensure_demos(benchmark_name: str, tasks, n: int, data_dir=None, obs_mode: str = "state", image_size: int = 64,
                 extra_steps: int = 5, workers: int = 2, progress=None) -> dict[str, Path]:
    """Make sure a demo file with >= n episodes exists per task (resumable); returns task -> path."""
    paths = {t: demo_path(data_dir, benchmark_name, t, obs_mode, image_size) for t in tasks}
    todo = [t for t, p in paths.items() if count_demos(p) < n]
    if todo:
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=max(1, min(workers, len(todo))), mp_context=ctx) as pool:
            futs = {pool.submit(record_task, benchmark_name, t, n, str(paths[t]), obs_mode, image_size, extra_steps): t
                    for t in todo}
            for fut in cf.as_completed(futs):
                info = fut.result()
                if progress is not None:
                    progress(info)
    return paths


def load_task_demos(paths: dict[str, Path], obs_shapes: dict, action_dim: int, n: int | None = None) -> dict[str, Demos]:
    out = {}
    for task, p in paths.items():
        d = read_demos(p, obs_shapes, action_dim)
        if n is not None:
            d.episodes = d.episodes[:n]
        out[task] = d
    return out
