"""LIBERO (the [libero] extra, installed by .ci/run): the real simulator, real hdf5 files."""
from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

pytest.importorskip("libero", reason="LIBERO extra not installed (pip install -e '.[libero]')")

from limode.benchmarks.libero import OBJECT_DIM, PER_OBJECT, LiberoBenchmark, init_states  # noqa: E402
from limode.data.hdf5 import Demos, Episode, write_demos  # noqa: E402

TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"  # libero_object task 0


@pytest.fixture(scope="module")
def bench():
    return LiberoBenchmark()


@pytest.fixture(scope="module")
def env(bench):
    e = bench.make_env(TASK, "state")
    yield e
    e.close()


def test_suites_and_caps(bench):
    assert [len(bench.split(s)) for s in ("libero_object", "libero_spatial", "libero_goal", "libero_10",
                                          "libero_90")] == [10, 10, 10, 10, 90]
    assert bench.split("libero_object")[0] == TASK
    assert bench.split("libero_long") == bench.split("libero_10")
    assert bench.instruction(TASK) == "pick up the alphabet soup and place it in the basket"
    assert bench.max_steps(TASK) == 280
    with pytest.raises(ValueError, match="did you mean"):
        bench.check_task(TASK + "s")


def test_env_reset_step_and_layouts(bench, env):
    """Eval resets start from the suite's fixed init states, demo resets from sampled layouts."""
    obs = env.reset(bench.eval_seed(TASK, 3))
    shapes = bench.file_obs_shapes("state", 128)
    assert {k: v.shape for k, v in obs.items() if k in shapes} == shapes
    pol = bench.to_policy_obs(obs)
    assert {k: v.shape for k, v in pol.items()} == bench.obs_shapes("state")
    assert pol["object"].shape == (OBJECT_DIM,)
    # objects start where init state 3 puts them (up to the settle steps)
    m = env.control.sim.model
    adr = [m.jnt_qposadr[m.joint(f"{n}_joint0").id] for n in env._objects]
    init_xy = np.array([init_states(TASK)[3][1 + a:3 + a] for a in adr])
    now = np.array([obs["object"][PER_OBJECT * i:PER_OBJECT * i + 2] for i in range(len(adr))])
    assert np.abs(now - init_xy).max() < 0.01
    o2 = env.reset(bench.demo_seed(TASK, 0))
    assert not np.allclose(o2["object"], obs["object"])
    o3 = env.reset(bench.demo_seed(TASK, 0))
    np.testing.assert_allclose(o3["object"], o2["object"])  # seeded: reproducible
    obs, success = env.step(np.zeros(7))
    assert isinstance(success, bool) and not success
    assert env.sim_state().shape == init_states(TASK)[0].shape


def test_official_layout_reader_derives_object_states(bench, env, tmp_path):
    """An official-style file (no obs/object, suite sub-folder, *_demo.hdf5) reads into policy
    obs; the object vector comes from the recorded simulator states."""
    obs = env.reset(bench.demo_seed(TASK, 1))
    frames, states, actions = [], [], []
    rng = np.random.default_rng(0)
    for _ in range(6):
        frames.append(obs)
        states.append(env.sim_state())
        a = np.r_[rng.uniform(-0.5, 0.5, 6), -1.0]
        actions.append(a)
        obs, _ = env.step(a)
    keys = ("joint_states", "gripper_states", "ee_pos", "ee_ori", "ee_states")
    ep = Episode({k: np.stack([f[k] for f in frames]) for k in keys}, np.array(actions, np.float32), np.stack(states))
    path = tmp_path / "libero_object" / f"{TASK}_demo.hdf5"
    write_demos(path, Demos("", "", [ep, ep]), "libero", {"problem_info": json.dumps(
        {"language_instruction": bench.instruction(TASK)})})
    with h5py.File(path, "r+") as f:  # official files carry no task attribute
        del f["data"].attrs["task"], f["data"].attrs["instruction"]
    assert bench.find_demo_file(tmp_path, TASK) == path
    demos = bench.read_demos(path, "state", 128)
    assert demos.task == TASK and len(demos.episodes) == 2
    got = demos.episodes[0].obs
    assert got["proprio"].shape == (6, 12)
    # robosuite's observations read body poses from the kinematics of the last physics substep,
    # the saved state is the qpos after it: moving (settling) objects differ by one 2 ms substep
    np.testing.assert_allclose(got["object"], np.stack([f["object"] for f in frames]), atol=3e-3)


def test_reader_names_missing_states(bench, tmp_path):
    ep = Episode({"joint_states": np.zeros((3, 7)), "gripper_states": np.zeros((3, 2)), "ee_pos": np.zeros((3, 3)),
                  "ee_ori": np.zeros((3, 3))}, np.zeros((3, 7), np.float32))
    path = tmp_path / f"{TASK}_demo.hdf5"
    write_demos(path, Demos(TASK, "x", [ep]), "libero")
    with pytest.raises(ValueError, match="demo_0 has neither"):
        bench.read_demos(path, "state", 128)
    with pytest.raises(ValueError, match="agentview_rgb missing"):
        bench.read_demos(path, "image", 128)


def test_evaluator_runs_a_policy_on_libero(bench):
    import torch

    from limode.config import PolicyConfig
    from limode.eval.evaluator import Evaluator
    from limode.policy.model import Policy

    torch.manual_seed(0)
    pol = Policy(PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=3, language="onehot"),
                 bench.obs_shapes("state"), bench.action_dim, 4)
    ev = Evaluator(bench, episodes=2, max_steps=5, workers=1, obs_mode="state", image_size=128)
    try:
        assert ev.evaluate(pol, TASK, np.eye(4, dtype=np.float32)[0]) == 0.0
    finally:
        ev.close()


def test_recorded_demos_never_start_from_an_eval_init_state(bench, env, tmp_path):
    """`limode demos` for LIBERO: the scripted expert's episode is kept in the official layout, and
    its first state is none of the suite's fixed init states (those are kept for evaluation)."""
    from limode.recording import record_task

    path = tmp_path / f"{TASK}_demo.hdf5"
    info = record_task("libero", TASK, 1, str(path), extra_steps=2)
    assert info["kept"] == 1
    with h5py.File(path, "r") as f:
        g = f["data"]
        assert json.loads(g.attrs["problem_info"])["language_instruction"] == bench.instruction(TASK)
        assert g.attrs["bddl_file_name"].endswith(".bddl")
        assert {"joint_states", "gripper_states", "ee_pos", "ee_ori", "ee_states", "object"} <= set(g["demo_0/obs"])
        start = g["demo_0/states"][0]
    inits = init_states(TASK)
    m = env.control.sim.model  # the module's env of the task (a second one costs seconds)
    adr = np.array([m.jnt_qposadr[m.joint(f"{n}_joint0").id] for n in env._objects])
    cols = (1 + adr[:, None] + np.arange(2)[None]).ravel()  # objects' xy in the flattened state (time first)

    def gap(state):  # per init state: the largest object xy offset (settling barely moves xy)
        return np.abs(inits[:, cols] - state[cols]).max(axis=1)

    env.reset(bench.eval_seed(TASK, 3))  # the metric recognises an eval start ...
    assert gap(env.sim_state()).argmin() == 3 and gap(env.sim_state()).min() < 1e-3
    g = gap(start)  # ... and the demo starts from none of them
    assert g.min() > 2e-3, f"demo starts {g.min():.4f} m from init state {g.argmin()}"
    demos = bench.read_demos(path, "state", 128)
    assert demos.episodes[0].obs["proprio"].shape[1] == 12


def test_demos_an_earlier_limode_recorded_from_eval_init_states_are_refused(bench, tmp_path):
    """Before the evaluation seeds moved above every demo range, the demo seeds of the table's
    tasks at index >= 100 were read as evaluation seeds: such a file in the cache is named as stale,
    not trained on; the same task's file of today's scheme, and an early task's old file, pass."""
    from limode.benchmarks.libero import task_table
    from limode.recording import plan_demos

    names = list(task_table())
    late, early = names[100], names[0]
    ep = Episode({"joint_states": np.zeros((3, 7))}, np.zeros((3, 7), np.float32))
    folder = tmp_path / "demos"

    def write(task, attrs):
        write_demos(folder / bench.demo_filename(task), Demos(task, "x", [ep]), "libero",
                    {"action_noise": 0.1, **attrs})

    write(late, {})  # what an earlier limode wrote: no eval_seed_base
    write(early, {})
    with pytest.raises(ValueError, match="evaluation init states"):
        plan_demos(bench, [late], 1, folder, "state", 128, 0.1)
    assert plan_demos(bench, [early], 1, folder, "state", 128, 0.1)[1] == []
    write(late, bench.file_attrs(late))
    assert plan_demos(bench, [late], 1, folder, "state", 128, 0.1)[1] == []
