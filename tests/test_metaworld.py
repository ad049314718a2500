"""Real Meta-World: env adapter, seeded layouts, scripted demonstrations."""
import numpy as np
import pytest

from limode.benchmarks import get_benchmark
from limode.benchmarks.metaworld import BASE_TASKS, CW10, MT50
from limode.recording import record_task
from limode.data.hdf5 import read_demos


@pytest.fixture(scope="module")
def bench():
    return get_benchmark("metaworld")


def test_splits(bench):
    assert len(MT50) == 50 and len(CW10) == 10 and len(BASE_TASKS) == 40
    assert not set(CW10) & set(BASE_TASKS)
    assert all(bench.instruction(t) for t in MT50)
    with pytest.raises(ValueError, match="did you mean push-v3"):
        bench.check_task("push-v2")


def test_seeded_layouts_are_reproducible_and_fresh(bench):
    env = bench.make_env("push-v3")
    a = env.reset(bench.eval_seed("push-v3", 0))
    b = env.reset(bench.eval_seed("push-v3", 1))
    c = env.reset(bench.eval_seed("push-v3", 0))
    assert a["proprio"].shape == (4,) and a["object"].shape == (35,)
    np.testing.assert_array_equal(a["object"], c["object"])
    assert not np.array_equal(a["object"], b["object"])
    obs, success = env.step(np.zeros(4))
    assert isinstance(success, bool) and obs["object"].dtype == np.float32
    assert bench.demo_seed("push-v3", 5) != bench.eval_seed("push-v3", 5)


def test_envs_built_from_the_cached_benchmark_replay_the_gym_make_episodes(bench):
    """Envs come from Meta-World's MT1 object (built once per task), not gym.make each time: the
    same layouts, observations and success as an env made by gym.make("Meta-World/MT1")."""
    import gymnasium as gym
    import metaworld  # noqa: F401  (registers Meta-World/*)

    rng = np.random.default_rng(0)
    for task in ("push-wall-v3", "hammer-v3"):
        ref_gym = gym.make("Meta-World/MT1", env_name=task, seed=0)
        ref_gym.reset()
        ref = ref_gym.unwrapped
        ref._freeze_rand_vec, ref.seeded_rand_vec = False, True
        ours = bench.make_env(task)
        for seed in (bench.eval_seed(task, 0), bench.eval_seed(task, 3)):
            ref.seed(seed)
            raw, _ = ref.reset()
            np.testing.assert_array_equal(ours.reset(seed)["object"], raw[4:39].astype(np.float32))
            for _ in range(25):
                a = rng.uniform(-1, 1, 4)
                raw, _, _, _, info = ref.step(a)
                obs, success = ours.step(a)
                np.testing.assert_array_equal(obs["proprio"], raw[:4].astype(np.float32))
                np.testing.assert_array_equal(obs["object"], raw[4:39].astype(np.float32))
                assert success == (info["success"] > 0.5)
        ours.close()
        ref_gym.close()


def test_contact_check_from_arrays_gives_meta_worlds_steps_exactly(bench):
    """Our envs replace Meta-World's `touching_object` (a Python loop over contact structs) by one
    over MuJoCo's contact arrays. Step by step along expert episodes with noise, which grasp and
    push the object, the patched env returns what the plain env returns: observation, reward and
    every info entry, bit for bit; and the pads do touch the object on some of those steps."""
    from metaworld.sawyer_xyz_env import SawyerXYZEnv

    rng = np.random.default_rng(0)
    touched = 0
    for task in ("push-wall-v3", "stick-pull-v3", "shelf-place-v3", "pick-place-v3"):
        fast, plain = bench.make_env(task), bench.make_env(task)
        del plain.env.touching_object  # back to the class's own method
        expert = bench.expert(task)
        for i in range(2):
            seed = bench.eval_seed(task, i)
            fast.reset(seed), plain.reset(seed)
            for _ in range(150):
                a = np.clip(expert(plain) + rng.normal(0, 0.1, 4), -1, 1)
                obj = plain.env._get_id_main_object()
                touched += SawyerXYZEnv.touching_object(plain.env, obj)
                assert fast.env.touching_object(obj) == SawyerXYZEnv.touching_object(plain.env, obj)
                raw_f, r_f, _, _, info_f = fast.env.step(a)
                raw_p, r_p, _, _, info_p = plain.env.step(a)
                np.testing.assert_array_equal(raw_f, raw_p)
                assert r_f == r_p and info_f == info_p
                fast.raw = plain.raw = raw_p
        fast.close(), plain.close()
    assert touched > 20, touched
    import pickle

    copy = pickle.loads(pickle.dumps(fast.env))  # Meta-World's envs pickle; ours still do, check included
    assert copy.touching_object.args[0] is copy


def test_envs_of_a_new_task_can_be_built_from_several_threads(bench):
    """`limode eval --server` builds one env per episode thread; Meta-World's MT1 object (built
    once per task) draws from NumPy's global RNG, so it must not be built twice at once."""
    from concurrent.futures import ThreadPoolExecutor

    task = "door-open-v3"
    with ThreadPoolExecutor(8) as pool:
        envs = list(pool.map(lambda _: bench.make_env(task), range(8)))
    first = [e.reset(bench.eval_seed(task, 2))["object"] for e in envs]
    for o in first[1:]:
        np.testing.assert_array_equal(o, first[0])
    for e in envs:
        e.close()


def test_expert_demos_are_successful_fresh_layouts(bench, tmp_path):
    p = tmp_path / "reach.hdf5"
    info = record_task("metaworld", "reach-v3", 3, str(p), extra_steps=2)
    assert info["kept"] == 3
    d = read_demos(p, bench.obs_shapes("state"), 4)
    assert d.instruction == bench.instruction("reach-v3") and len(d.episodes) == 3
    starts = [ep.obs["object"][0] for ep in d.episodes]
    assert len({s.tobytes() for s in starts}) == 3  # every demo its own layout
    env = bench.make_env("reach-v3")
    evals = [env.reset(bench.eval_seed("reach-v3", i))["object"] for i in range(5)]
    assert not any(np.array_equal(s, e) for s in starts for e in evals)
    # replaying the recorded actions from the same seed reproduces success
    env.reset(bench.demo_seed("reach-v3", 0))
    ok = False
    for a in d.episodes[0].actions:
        _, ok = env.step(a)
        if ok:
            break
    assert ok


def test_noisy_recording_executes_perturbed_actions_and_keeps_clean_labels(bench, tmp_path):
    import h5py

    from limode.recording import ensure_demos

    clean, noisy = (tmp_path / d / bench.demo_filename("reach-v3") for d in ("clean", "noisy"))
    for p, sigma in ((clean, 0.0), (noisy, 0.3)):
        p.parent.mkdir()
        record_task("metaworld", "reach-v3", 1, str(p), extra_steps=2, action_noise=sigma)
    c, n = (read_demos(p, bench.obs_shapes("state"), 4).episodes[0] for p in (clean, noisy))
    np.testing.assert_array_equal(c.actions[0], n.actions[0])  # same layout, same first expert action
    assert not np.allclose(c.obs["proprio"][1:5], n.obs["proprio"][1:5])  # the executed actions differ
    with h5py.File(noisy) as f:
        assert f["data"].attrs["action_noise"] == 0.3

    def replay(ep):  # the stored labels, executed open-loop from the demo's own seed
        env = bench.make_env("reach-v3")
        env.reset(bench.demo_seed("reach-v3", 0))
        return np.stack([env.step(a)[0]["proprio"] for a in ep.actions[:20]])

    np.testing.assert_allclose(replay(c), c.obs["proprio"][1:21], atol=1e-6)  # clean: labels = executed
    assert np.abs(replay(n) - n.obs["proprio"][1:21]).max() > 1e-3  # noisy: labels are not what ran
    # a file recorded with another noise is refused, by name, rather than silently reused
    with pytest.raises(ValueError, match="action_noise"):
        ensure_demos("metaworld", ["reach-v3"], 1, data_dir=noisy.parent, action_noise=0.0)


def test_image_observations_are_upright_uint8(bench):
    env = bench.make_env("push-v3", obs_mode="image", image_size=48)
    obs = env.reset(bench.eval_seed("push-v3", 0))
    img = obs["corner_rgb"]
    assert img.shape == (48, 48, 3) and img.dtype == np.uint8
    assert img.std() > 5  # a real rendering, not a blank frame
    # upright (the raw corner camera renders upside down): light backdrop on top, dark table below
    assert img[:6].mean() > img[-6:].mean() + 10


def test_rollouts_of_one_policy_and_seeds_are_identical(bench):
    """The trainer reuses the selected checkpoint's success as S[k][k] instead of measuring it
    again: that rests on a rollout being a function of the weights and the seeds alone. Checked on
    the trajectories (every env's final raw state), not only the success flags."""
    import torch

    from limode.config import PolicyConfig
    from limode.eval import evaluator
    from limode.policy import Policy

    torch.manual_seed(0)
    pol = Policy(PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=3), bench.obs_shapes("state"), 4, 8)
    with torch.no_grad():
        pol.head.mean.bias.normal_(0, 1.0)  # an untrained head barely moves the arm: make it move
    lang = np.ones(8, np.float32)
    seeds = [bench.eval_seed("push-v3", i) for i in range(3)]
    finals = []
    for _ in range(2):
        evaluator.run_episodes(pol, "metaworld", "push-v3", seeds, lang, 30)
        envs = evaluator._ENVS[("metaworld", "push-v3", "state", 64)]
        finals.append(np.stack([e.raw for e in envs[:3]]))
    start = np.stack([bench.make_env("push-v3").reset(s)["proprio"][:3] for s in seeds])
    assert np.linalg.norm(finals[0][:, :3] - start, axis=1).min() > 0.05  # the policy moved every hand
    np.testing.assert_array_equal(finals[0], finals[1])


def test_rollout_workers_return_the_in_process_results(bench):
    """Evaluation on worker processes (eval.workers > 1) gets the policy pickled for inference
    (a LiMoDE policy without its replay memory) and returns what in-process evaluation does."""
    import torch

    from limode.config import PolicyConfig
    from limode.eval.evaluator import Evaluator
    from limode.moe import LiMoEAM, attach
    from limode.policy import Policy

    torch.manual_seed(0)
    pol = Policy(PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=3), bench.obs_shapes("state"), 4, 8)
    banks = attach(pol.transformer, lambda lin: LiMoEAM(lin, rank=2, top_k=2))
    with torch.no_grad():
        pol.head.mean.bias.normal_(0, 1.0)
        for b in banks:
            for _ in range(2):
                b.add_expert()
                b.B_new.normal_(0, 0.5)
                b.remember(torch.randn(200, b.base.in_features))
    lang = np.ones(8, np.float32)
    got = {}
    for workers in (1, 2):
        ev = Evaluator(bench, episodes=6, max_steps=25, workers=workers, obs_mode="state", image_size=64)
        try:
            got[workers] = ev.evaluate(pol, "drawer-close-v3", lang)
        finally:
            ev.close()
    assert 0 < got[1] < 1 and got[1] == got[2]  # some episodes succeed, some do not: seeds matter
    assert all(b.memory_sizes() == [200, 200] for b in banks)
