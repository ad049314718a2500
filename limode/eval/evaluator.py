"""Rollout evaluation in parallel worker processes.

A persistent pool of fresh workers (`limode.utils.spawn_pool`, one torch thread each) lives for
the whole run. Each evaluation ships the policy (pickled, CPU) and a chunk of held-out seeds to every worker; a
worker steps its envs in lock-step and runs one batched policy forward per step for all its
envs. Envs are cached per worker. Memory decides how many: Meta-World envs are light and cached
for every task; a LIBERO env holds ~1.9 GB, so a worker keeps at most `lockstep_envs` envs of
the task it is evaluating and runs a longer chunk in several lock-step rounds.
"""
from __future__ import annotations

import io

import numpy as np
import torch

from limode.moe.limoeam import memory_left_out
from limode.utils import spawn_pool, stop_pool

_ENVS: dict = {}


def _init_worker():
    torch.set_num_threads(1)
    import warnings

    warnings.filterwarnings("ignore")


def cached_envs(bench, task, n, obs_mode, image_size, keep_other_tasks: bool):
    key = (bench.name, task, obs_mode, image_size)
    if not keep_other_tasks:  # free the other tasks' envs before building this one's
        for k in [k for k in _ENVS if k != key]:
            for env in _ENVS.pop(k):
                env.close()
    lst = _ENVS.setdefault(key, [])
    while len(lst) < n:
        lst.append(bench.make_env(task, obs_mode, image_size))
    return lst[:n]


def run_episodes(policy, benchmark_name: str, task: str, seeds: list[int], lang: np.ndarray, max_steps: int,
                 obs_mode: str = "state", image_size: int = 64, max_envs: int | None = None) -> list[bool]:
    """Run len(seeds) episodes of `task`, at most `max_envs` at a time in lock-step, one batched
    policy forward per step."""
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(benchmark_name)
    max_envs = max_envs or bench.lockstep_envs
    out = []
    for i in range(0, len(seeds), max_envs):
        out += _lockstep(policy, bench, task, seeds[i:i + max_envs], lang, max_steps, obs_mode, image_size,
                         keep_other_tasks=bench.light_envs)
    return out


def _lockstep(policy, bench, task, seeds, lang, max_steps, obs_mode, image_size, keep_other_tasks) -> list[bool]:
    from limode.policy.rollout import RolloutPolicy

    policy.eval()
    envs = cached_envs(bench, task, len(seeds), obs_mode, image_size, keep_other_tasks)
    keys = list(policy.obs_shapes)
    rp = RolloutPolicy(policy, torch.as_tensor(lang, dtype=torch.float32)[None].expand(len(envs), -1))

    def stack(frames: list[dict]) -> dict:
        return {k: torch.from_numpy(np.stack([f[k] for f in frames])) for k in keys}

    first = [bench.to_policy_obs(env.reset(s)) for env, s in zip(envs, seeds)]
    policy.check_obs({k: torch.from_numpy(first[0][k])[None, None] for k in keys})  # clear error on a mismatch
    rp.observe(stack(first))
    done = np.zeros(len(envs), dtype=bool)
    success = np.zeros(len(envs), dtype=bool)
    for _ in range(max_steps):
        act_idx = np.flatnonzero(~done)
        if act_idx.size == 0:
            break
        idx = torch.from_numpy(act_idx)
        actions = rp.act(idx).numpy()
        frames = []
        for a, i in zip(actions, act_idx):
            o, ok = envs[i].step(a)
            frames.append(bench.to_policy_obs(o))
            if ok:
                success[i] = done[i] = True
        rp.observe(stack(frames), rows=idx)
    return success.tolist()


def _worker_job(blob: bytes, benchmark_name, task, seeds, lang, max_steps, obs_mode, image_size, max_envs):
    policy = torch.load(io.BytesIO(blob), weights_only=False, map_location="cpu")  # a worker never touches a GPU
    return run_episodes(policy, benchmark_name, task, seeds, lang, max_steps, obs_mode, image_size, max_envs)


def cpu_policy(policy):
    """`policy` itself when it lies on the CPU; else a CPU copy of it (a GPU run's: rollouts
    run on the CPU, in-process or in the workers), without the replay memory. Through torch's
    serialisation with map_location="cpu", so every tensor it holds lands on the CPU, the
    per-forward statistics and caches kept as plain attributes included."""
    if all(t.device.type == "cpu" for t in (*policy.parameters(), *policy.buffers())):
        return policy
    buf = io.BytesIO()
    with memory_left_out(policy):  # the memory stays on the device, out of the copy
        torch.save(policy, buf)
    buf.seek(0)
    return torch.load(buf, weights_only=False, map_location="cpu")


CHECK_OFFSET = 50_000  # check layouts: demo seeds this far on (recording stops long before)


class Evaluator:
    """evaluate(policy, task, lang) -> success rate over `episodes` held-out layouts."""

    def __init__(self, benchmark, episodes: int, max_steps: int | None, workers: int, obs_mode: str,
                 image_size: int):
        self.bench, self.episodes = benchmark, episodes
        self.workers = benchmark.max_workers(max(1, workers))  # LIBERO: as many as memory allows
        self.max_steps = max_steps  # None: the benchmark's cap per task
        self.obs_mode, self.image_size = obs_mode, image_size
        self._pool = None

    @classmethod
    def from_config(cls, benchmark, cfg, obs_mode: str | None = None, image_size: int | None = None,
                    max_steps: int | None = None) -> "Evaluator":
        """From a RunConfig's eval and policy sections (obs mode / image size may come from a checkpoint)."""
        return cls(benchmark, cfg.eval.episodes, max_steps or cfg.eval.max_steps, cfg.eval.workers,
                   obs_mode or cfg.policy.obs_mode, image_size or cfg.policy.image_size)

    def _get_pool(self):
        if self._pool is None and self.workers > 1:
            self._pool = spawn_pool(self.workers, _init_worker)
        return self._pool

    def plan(self, task: str, max_steps: int | None = None, layouts: str = "heldout",
             episodes: int | None = None) -> tuple[list[int], int]:
        """The layouts (seeds) and the step cap of `task`'s episodes. layouts="heldout": the
        evaluation's; "check": layouts neither demonstrated nor evaluated (a learner's own check
        of its behaviour, which must not look at the evaluation's layouts), `episodes` of them."""
        n = self.episodes if episodes is None else episodes
        if layouts == "heldout":
            seeds = [self.bench.eval_seed(task, i) for i in range(n)]
        elif layouts == "check":  # far past any demo attempt of the task's demo-seed range
            seeds = [self.bench.demo_seed(task, CHECK_OFFSET + i) for i in range(n)]
        else:
            raise ValueError(f"layouts must be 'heldout' or 'check', got {layouts!r}")
        cap = self.max_steps or self.bench.max_steps(task)
        return seeds, min(max_steps or cap, cap)

    def evaluate(self, policy, task: str, lang: np.ndarray, max_steps: int | None = None, layouts: str = "heldout",
                 episodes: int | None = None) -> float:
        policy = cpu_policy(policy)
        seeds, max_steps = self.plan(task, max_steps, layouts, episodes)
        max_envs = self.bench.lockstep_envs
        was_training = policy.training
        policy.eval()
        pool = self._get_pool()
        try:
            if pool is None:
                results = run_episodes(policy, self.bench.name, task, seeds, lang, max_steps,
                                       self.obs_mode, self.image_size, max_envs)
            else:
                buf = io.BytesIO()
                with memory_left_out(policy):  # the workers act: training-only state stays here
                    torch.save(policy, buf)
                blob = buf.getvalue()
                chunks = [c.tolist() for c in np.array_split(seeds, self.workers) if len(c)]
                futs = [pool.submit(_worker_job, blob, self.bench.name, task, c, lang, max_steps,
                                    self.obs_mode, self.image_size, max_envs) for c in chunks]
                try:
                    results = [r for f in futs for r in f.result()]
                except BaseException:  # a failed worker or Ctrl-C: stop the others now
                    stop_pool(pool)
                    self._pool = None
                    raise
        finally:
            policy.train(was_training)
        return float(np.mean(results))

    def close(self):
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None
