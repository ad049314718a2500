"""`limode eval`: a checkpoint, or a served policy, on held-out layouts of its tasks.

Both run the same episodes (the benchmark's held-out layouts, its step cap per task) and return
{task: success rate}; `progress(task, rate)` is called as each task finishes.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def check_benchmark(have: str | None, where: str, want: str, benchmark_from: str | None) -> None:
    """A benchmark asked for (`want`, chosen by the options `benchmark_from`, e.g. "--preset
    libero-quick") must be the one a checkpoint or server names (`have`, from `where`)."""
    if benchmark_from and have is not None and have != want:
        raise ValueError(f"benchmark mismatch: {where} says {have!r}, but {benchmark_from} is for {want!r}; "
                         f"give a {have} preset, or leave {benchmark_from.split()[0]} out (then {have} is used)")


def eval_tasks(cfg, described: dict, tasks, where: str, benchmark_from: str | None = None):
    """The benchmark and tasks to evaluate: `tasks`, else those a checkpoint spec or a server's
    metadata (`described`) names; every one checked against the benchmark. With `benchmark_from`
    (the options that chose `cfg.benchmark`), a checkpoint or server of another benchmark is an
    error, before any environment is made."""
    from limode.benchmarks import get_benchmark

    check_benchmark(described.get("benchmark"), where, cfg.benchmark, benchmark_from)
    bench = get_benchmark(described.get("benchmark", cfg.benchmark))
    tasks = tuple(tasks) if tasks else tuple(described.get("tasks", ()))
    if not tasks:
        raise ValueError(f"no tasks: pass --tasks ({where} names none)")
    for t in tasks:
        bench.check_task(t)
    return bench, tasks


def evaluate_checkpoint(cfg, checkpoint: Path, tasks=None, max_steps: int | None = None, progress=None,
                        benchmark_from: str | None = None) -> dict:
    """Roll out `checkpoint` on `tasks` (default: the tasks it learned); a checkpoint that picks
    its weights by task id (TAIL, PackNet) runs each task with that task's weights. With
    `benchmark_from`, a checkpoint of another benchmark than `cfg.benchmark` is refused."""
    import torch

    from limode.checkpoint import checkpoint_learner, load_checkpoint
    from limode.eval.evaluator import Evaluator
    from limode.policy.language import task_embeddings

    torch.set_num_threads(cfg.threads)
    policy, spec = load_checkpoint(Path(checkpoint))
    bench, tasks = eval_tasks(cfg, spec, tasks, str(Path(checkpoint) / "config.json"), benchmark_from)
    lang = task_embeddings(bench, tasks, policy.cfg.language)
    learner = checkpoint_learner(spec)
    by_id = learner.needs_task_id()  # the oracle task id: the task's position in the checkpoint's sequence
    learned = list(spec.get("tasks", ()))
    for t in tasks if by_id else ():
        if t not in learned:
            raise ValueError(f"{checkpoint} picks its adapters by task id and has none for {t!r}; it learned {learned}")
    ev = Evaluator.from_config(bench, cfg, policy.cfg.obs_mode, policy.cfg.image_size, max_steps)
    rows = {}
    try:
        for t, l in zip(tasks, lang):
            rows[t] = ev.evaluate(learner.select_task(policy, learned.index(t)) if by_id else policy, t, l)
            if progress:
                progress(t, rows[t])
    finally:
        ev.close()
    return rows


def evaluate_server(cfg, url: str, tasks=None, max_steps: int | None = None, api_key: str | None = None,
                    progress=None, benchmark_from: str | None = None) -> tuple[dict, dict]:
    """The same episodes as `evaluate_checkpoint`, each action from the server at `url` ->
    (rows, the server's metadata)."""
    import torch

    from limode.eval.evaluator import Evaluator
    from limode.serve import Client, ServerError, remote_episodes

    torch.set_num_threads(cfg.threads)
    try:
        with Client(url, api_key) as c:
            meta = c.metadata
    except (OSError, ServerError) as e:
        raise ValueError(f"--server {url}: cannot connect ({e})") from None
    bench, tasks = eval_tasks(cfg, meta, tasks, "the server's metadata", benchmark_from)
    obs_mode = "image" if any(len(v["shape"]) == 3 for v in meta["obs"].values()) else "state"
    image = [v["shape"][0] for v in meta["obs"].values() if len(v["shape"]) == 3]
    ev = Evaluator.from_config(bench, cfg, obs_mode, image[0] if image else None, max_steps)
    rows = {}
    for t in tasks:
        seeds, steps = ev.plan(t)
        rows[t] = float(np.mean(remote_episodes(url, bench.name, t, seeds, steps, ev.obs_mode, ev.image_size, api_key)))
        if progress:
            progress(t, rows[t])
    return rows, meta


def evaluate(cfg, checkpoint: Path | None = None, server: str | None = None, tasks=None,
             max_steps: int | None = None, api_key: str | None = None, progress=None,
             benchmark_from: str | None = None) -> dict:
    """`limode eval`: a checkpoint's or a server's success per task -> {source..., "success": rows}."""
    if server:
        rows, meta = evaluate_server(cfg, server, tasks, max_steps, api_key, progress, benchmark_from)
        return {"server": server, "checkpoint": meta.get("checkpoint"), "success": rows}
    if checkpoint:
        return {"checkpoint": str(checkpoint), "success": evaluate_checkpoint(cfg, Path(checkpoint), tasks, max_steps,
                                                                              progress, benchmark_from)}
    raise ValueError("--checkpoint is required (or --server URL to evaluate a served policy)")


__all__ = ["check_benchmark", "eval_tasks", "evaluate", "evaluate_checkpoint", "evaluate_server"]
