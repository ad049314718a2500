"""The benchmark contract: what the trainer, the data code and the evaluator use of a benchmark.

A benchmark is one file or folder under `limode.benchmarks` with a class that satisfies
`Benchmark`, registered by name in `limode.benchmarks.BENCHMARKS`; callers receive the object
(`get_benchmark(name)`), never branch on its name. `tests/test_benchmarks.py` checks every
registered benchmark against this contract.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Env(Protocol):
    """One simulator instance of one task, in the policy's observation layout."""

    def reset(self, seed: int) -> dict[str, np.ndarray]: ...

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]: ...  # (obs, success)

    def close(self) -> None: ...


@runtime_checkable
class Benchmark(Protocol):
    name: str
    tasks: tuple[str, ...]  # every task name the benchmark knows
    action_dim: int
    default_split: str  # the lifelong split `limode demos` uses when none is given
    default_image_size: int  # camera size in image mode
    demo_action_noise: float  # data.action_noise's default (limode.recording.resolve_noise)
    light_envs: bool  # envs are cheap enough for a rollout worker to keep every task's
    lockstep_envs: int  # at most this many envs a rollout worker steps together

    def split(self, name: str) -> tuple[str, ...]: ...

    def check_task(self, task: str) -> None: ...  # ValueError naming the task and close matches

    def instruction(self, task: str) -> str: ...

    def max_steps(self, task: str) -> int: ...  # the episode cap of the benchmark's protocol

    def obs_shapes(self, obs_mode: str, image_size: int) -> dict[str, tuple[int, ...]]: ...

    def file_obs_shapes(self, obs_mode: str, image_size: int) -> dict[str, tuple[int, ...]]: ...

    def to_policy_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def make_env(self, task: str, obs_mode: str, image_size: int) -> Env: ...

    def expert(self, task: str) -> Callable: ...  # scripted expert: callable(env) -> action

    def demo_seed(self, task: str, i: int) -> int: ...

    def eval_seed(self, task: str, i: int) -> int: ...  # held-out layouts, disjoint from demo seeds

    def max_workers(self, wanted: int) -> int: ...  # rollout / demo workers that fit in memory

    def demo_filename(self, task: str) -> str: ...

    def find_demo_file(self, data_dir: Path, task: str) -> Path: ...

    def file_attrs(self, task: str) -> dict: ...  # written into the demo files limode records

    # why a demo file an earlier limode recorded must not be used (its hdf5 `data` attributes), or None
    def stale_demos(self, task: str, attrs: dict) -> str | None: ...

    def read_demos(self, path: Path, obs_mode: str, image_size: int): ...
