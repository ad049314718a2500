"""LIBERO scripted expert: goal parsing from real BDDL files, and a real-simulator rollout."""
import os

import numpy as np
import pytest

pytest.importorskip("libero")

from limode.benchmarks.libero.setup import ensure_libero  # noqa: E402


@pytest.fixture(scope="module")
def libero():
    ensure_libero()
    from libero.libero import benchmark, get_libero_path

    return benchmark, get_libero_path


def _bddl(libero, suite_name, task_id):
    benchmark, get_libero_path = libero
    suite = benchmark.get_benchmark_dict()[suite_name]()
    t = suite.get_task(task_id)
    return suite, os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file)


def test_parse_goal_two_predicates(libero):
    from limode.benchmarks.libero.experts import parse_goal

    benchmark, _ = libero
    suite = benchmark.get_benchmark_dict()["libero_10"]()
    names = [suite.get_task(i).name for i in range(suite.n_tasks)]
    i = next(k for k, n in enumerate(names) if "bottom_drawer" in n and "close_it" in n)
    _, path = _bddl(libero, "libero_10", i)
    goal = parse_goal(open(path).read())
    assert goal == [("close", ("white_cabinet_1_bottom_region",)),
                    ("in", ("akita_black_bowl_1", "white_cabinet_1_bottom_region"))]
    with pytest.raises(ValueError):
        parse_goal("(define (problem x) (:init))")


def test_expert_solves_libero_object_task0_from_init_state(libero):
    from libero.libero.envs.env_wrapper import ControlEnv

    from limode.benchmarks.libero.experts import LiberoExpert, parse_goal

    suite, path = _bddl(libero, "libero_object", 0)
    env = ControlEnv(bddl_file_name=path, use_camera_obs=False, has_renderer=False, has_offscreen_renderer=False)
    try:
        env.reset()
        obs = env.set_init_state(suite.get_task_init_states(0)[0])
        for _ in range(5):
            obs, *_ = env.step(np.array([0, 0, 0, 0, 0, 0, -1.0]))
        expert = LiberoExpert(env, parse_goal(open(path).read()))
        ok = False
        for _ in range(400):
            a = expert.act(obs)
            assert a.shape == (7,) and np.all(np.abs(a) <= 1.0)
            obs, _, done, _ = env.step(a)
            if done or env.check_success():
                ok = True
                break
        assert ok
    finally:
        env.close()
