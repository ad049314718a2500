"""Every registered benchmark against the contract (limode.benchmarks.base), on its real simulator."""
from __future__ import annotations

import importlib.util

import numpy as np
import pytest

from limode.benchmarks import BENCHMARKS, get_benchmark
from limode.benchmarks.base import Benchmark, Env
from limode.eval.evaluator import CHECK_OFFSET

NEEDS = {"libero": "libero"}  # benchmark -> the module its extra installs


@pytest.fixture(params=sorted(BENCHMARKS))
def bench(request):
    mod = NEEDS.get(request.param)
    if mod and importlib.util.find_spec(mod) is None:
        pytest.skip(f"{request.param}: its extra is not installed")
    return get_benchmark(request.param)


def test_benchmark_satisfies_the_contract(bench):
    assert isinstance(bench, Benchmark)
    suite = bench.split(bench.default_split)
    assert suite and set(suite) <= set(bench.tasks)
    with pytest.raises(ValueError, match="no-such-task"):
        bench.check_task("no-such-task")
    with pytest.raises(ValueError):
        bench.split("no-such-split")
    task = suite[0]
    assert bench.instruction(task) and bench.max_steps(task) > 0
    for t in suite[:3]:  # evaluation never sees a demo layout of the task
        demo = {bench.demo_seed(t, i) for i in range(50)}
        held_out = {bench.eval_seed(t, i) for i in range(50)}
        assert len(demo) == len(held_out) == 50 and not demo & held_out
    # over the whole table, each task's demo range (recording's attempts, then the rollout check's
    # layouts from CHECK_OFFSET on) lies apart from every evaluation layout and from the other tasks'
    last = CHECK_OFFSET + 49_999
    demo_ranges = sorted((bench.demo_seed(t, 0), bench.demo_seed(t, last)) for t in bench.tasks)
    eval_ranges = [(bench.eval_seed(t, 0), bench.eval_seed(t, 49)) for t in bench.tasks]  # LIBERO: 50 init states
    assert all(hi - lo == last for lo, hi in demo_ranges)
    assert all(a[1] < b[0] for a, b in zip(demo_ranges, demo_ranges[1:]))
    assert all(hi < e_lo or lo > e_hi for lo, hi in demo_ranges for e_lo, e_hi in eval_ranges)
    assert demo_ranges[-1][1] < min(lo for lo, _ in eval_ranges)  # (LIBERO: every seed below its eval range resets
    # to a sampled layout, from it on to a fixed init state)
    with pytest.raises(ValueError, match="seed index"):
        bench.demo_seed(task, last + 1)
    assert bench.demo_action_noise >= 0 and bench.lockstep_envs >= 1 and bench.max_workers(2) >= 1
    assert bench.demo_filename(task).endswith(".hdf5")


def test_benchmark_env_speaks_the_policy_layout(bench):
    task = bench.split(bench.default_split)[0]
    shapes = bench.obs_shapes("state", bench.default_image_size)
    env = bench.make_env(task, "state", bench.default_image_size)
    try:
        assert isinstance(env, Env)
        obs = bench.to_policy_obs(env.reset(bench.eval_seed(task, 0)))
        assert {k: v.shape for k, v in obs.items()} == shapes
        obs, success = env.step(np.zeros(bench.action_dim, dtype=np.float32))
        assert {k: v.shape for k, v in bench.to_policy_obs(obs).items()} == shapes and isinstance(success, bool)
    finally:
        env.close()
