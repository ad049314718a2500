"""The demonstrations a run trains on: recorded (or read from --data-dir) per task, cached."""
from __future__ import annotations

import numpy as np
import torch
from tqdm.auto import tqdm

from limode.config import RunConfig
from limode.engine.progress import BARS, log
from limode.recording import demo_path, ensure_demos, load_task_demos, plan_demos, resolve_noise


def prepare_demos(cfg: RunConfig, bench, tasks, strict: bool = True, lifelong: bool = False) -> dict:
    """Demos for `tasks` (generated when absent). strict=False (pre-training) leaves out, and
    names, the tasks the scripted expert cannot solve: the paper pre-trains on the LIBERO-90
    tasks that have demonstrations. `lifelong`: the tasks are learned one by one, so their files
    also get `data.heldout_demos` more demos (`heldout_demos` reads them; training never does)."""
    for t in tasks:
        bench.check_task(t)
    p = cfg.policy
    from limode.data.lerobot import is_lerobot

    if is_lerobot(cfg.data.data_dir):
        return _lerobot_demos(cfg, bench, tasks, strict)
    bar = tqdm(total=len(tasks), desc="demos", unit="task", **BARS)

    def done(info):
        bar.update(1)
        bar.set_postfix_str(f"{info['task']} {info['kept']}/{info['attempts']}")
        if "error" in info:
            log(f"no demonstrations for {info['task']}, left out: {info['error']}")

    n = cfg.data.demos_per_task + (cfg.data.heldout_demos if lifelong else 0)
    paths = ensure_demos(bench.name, tasks, n, cfg.data.data_dir, p.obs_mode, p.image_size,
                         cfg.data.extra_steps, cfg.eval.workers, progress=done, strict=strict,
                         action_noise=cfg.data.action_noise)
    bar.update(len(tasks) - bar.n)
    bar.close()
    return load_task_demos(bench, paths, p.obs_mode, p.image_size, cfg.data.demos_per_task)


def check_demo_inputs(cfg: RunConfig, bench, base_tasks=(), lifelong_tasks=()) -> None:
    """What `prepare_demos` would refuse, checked read only (task names, a user's --data-dir, held-out
    demos from a LeRobot dataset), so that a run refuses bad input before laying out its directory."""
    from limode.data.lerobot import is_lerobot

    for t in (*base_tasks, *lifelong_tasks):
        bench.check_task(t)
    lerobot = is_lerobot(cfg.data.data_dir)
    if lerobot and cfg.data.heldout_demos and lifelong_tasks:
        raise ValueError("data.heldout_demos: held-out demos are recorded ones; a LeRobot --data-dir has none")
    if lerobot or not cfg.data.data_dir:
        return  # a LeRobot dataset is read by its own reader; limode's cache records what it lacks
    p, noise = cfg.policy, resolve_noise(bench, cfg.data.action_noise)
    for tasks, n, strict in ((base_tasks, cfg.data.demos_per_task, False),
                             (lifelong_tasks, cfg.data.demos_per_task + cfg.data.heldout_demos, True)):
        if tasks:
            plan_demos(bench, list(tasks), n, cfg.data.data_dir, p.obs_mode, p.image_size, noise, strict)


def heldout_demos(cfg: RunConfig, bench, tasks) -> dict:
    """The `data.heldout_demos` demos of each lifelong task after its training demos, from the
    files `prepare_demos(..., lifelong=True)` made (empty without held-out demos)."""
    h, n = cfg.data.heldout_demos, cfg.data.demos_per_task
    if not h:
        return {}
    from limode.data.lerobot import is_lerobot

    if is_lerobot(cfg.data.data_dir):
        raise ValueError("data.heldout_demos: held-out demos are recorded ones; a LeRobot --data-dir has none")
    p = cfg.policy
    paths = {t: demo_path(cfg.data.data_dir, bench, t, p.obs_mode, p.image_size,
                          resolve_noise(bench, cfg.data.action_noise)) for t in tasks}
    out = load_task_demos(bench, paths, p.obs_mode, p.image_size, n + h)
    for t, d in out.items():
        if len(d.episodes) < n + h:
            raise ValueError(f"{paths[t]}: {len(d.episodes)} demos, fewer than demos_per_task + heldout_demos = {n + h}")
        d.episodes = d.episodes[n:]
    return out


@torch.no_grad()


def _lerobot_demos(cfg: RunConfig, bench, tasks, strict: bool) -> dict:
    """--data-dir is a LeRobotDataset: its episodes of `tasks` (at most data.demos_per_task each);
    nothing is recorded into a user's dataset."""
    from limode.data.lerobot import read_lerobot

    root = cfg.data.data_dir
    have = read_lerobot(root, bench, cfg.policy.obs_mode, cfg.policy.image_size, tasks, cfg.data.demos_per_task)
    missing = [t for t in tasks if t not in have]
    if missing and strict:
        raise ValueError(f"{root}: the LeRobot dataset has no episodes of {missing} (it has {sorted(have)})")
    for t in missing:
        log(f"no demonstrations for {t} in the LeRobot dataset {root}, left out")
    out = {}
    for t in tasks:
        if t in have:
            d = have[t]
            if len(d.episodes) < cfg.data.demos_per_task:
                log(f"{root}: {t} has {len(d.episodes)} episodes (data.demos_per_task is {cfg.data.demos_per_task})")
            d.episodes = d.episodes[:cfg.data.demos_per_task]
            out[t] = d
    return out


def episode_caps(cfg: RunConfig, demo_list) -> list[int | None]:
    """Per-task step caps: `max_steps_factor` x mean demo length, or the evaluator's own cap."""
    f = cfg.eval.max_steps_factor
    if not f:
        return [None] * len(demo_list)
    return [int(np.ceil(f * np.mean([len(e) for e in d.episodes]))) for d in demo_list]
