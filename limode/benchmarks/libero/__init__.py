"""LIBERO, the paper's benchmark: suites, env adapter, official-layout data, scripted experts.

Suites: libero_object, libero_spatial, libero_goal, libero_10 (= LIBERO-Long) and libero_90
(the pre-training tasks). Task names are LIBERO's own (`task.name`), unique over the suites.

Episodes: demonstrations start from freshly sampled layouts (the env's own placement sampler,
seeded); evaluation starts from the suite's fixed init states, as LIBERO's evaluation and the
official datasets do, so the two never share a start. Both begin with a few no-op steps that let
the objects settle, and success is LIBERO's `check_success()` (every goal predicate holds).

Files use the official hdf5 layout (`data/demo_i/obs/{agentview_rgb, eye_in_hand_rgb,
joint_states, gripper_states, ee_pos, ee_ori, ee_states}`, `actions`, `states`, `problem_info`),
plus `obs/object` in state mode. The policy sees
    proprio = [ee_pos, gripper_states, joint_states]                        (12,)
              (not ee_ori: the top-down gripper sits at an axis-angle of ~pi, where the vector
              flips sign under tiny rotations; the joint positions carry the orientation)
    object  = [pos, quat, pos relative to the gripper] of each object in the scene, then fixture
              joint positions, zero-padded (88,)
    agentview_rgb, eye_in_hand_rgb (image mode)  upright (H, W, 3) uint8
An official file without `obs/object` gets it from its `states` (set each state, read the objects).
"""
from __future__ import annotations

import contextlib
import functools
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from limode.benchmarks import BENCHMARKS
from limode.benchmarks.libero.setup import INSTALL_HINT, ensure_libero

SUITES = ("libero_object", "libero_spatial", "libero_goal", "libero_10", "libero_90")
ALIASES = {"libero_long": "libero_10", "libero-long": "libero_10", "libero-object": "libero_object",
           "libero-spatial": "libero_spatial", "libero-goal": "libero_goal", "libero-90": "libero_90",
           "libero-10": "libero_10"}
# step caps per suite (LeRobot's LIBERO evaluation settings)
MAX_STEPS = {"libero_spatial": 280, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
SETTLE_STEPS = 5  # no-op steps after every reset (LIBERO's evaluation waits for objects to settle)
NOOP = np.array([0, 0, 0, 0, 0, 0, -1.0])
MAX_OBJECTS, MAX_FIXTURE_JOINTS = 8, 8  # the largest LIBERO scene has 8 objects; fixtures pad to 8 joints
PER_OBJECT = 10  # position, quaternion, position relative to the end effector
OBJECT_DIM = PER_OBJECT * MAX_OBJECTS + MAX_FIXTURE_JOINTS
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")
_CAMERAS = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"}
# demo seeds sample layouts, 100,000 per task of the table; eval "seeds" index the fixed init states
# and lie above every task's demo range (130 tasks), inside numpy's 32-bit seed range
_DEMO_SEED, _EVAL_SEED, _PER_TASK = 0, 2_000_000_000, 100_000
_OLD_EVAL_SEED = 10_000_000  # the evaluation range before b5d68a5 (stale_demos)
ENV_GB = 1.9  # measured resident memory of one LIBERO env (1.5-1.9 GB)


@dataclass(frozen=True)
class TaskInfo:
    name: str
    suite: str
    index: int  # position in its suite
    language: str
    bddl: str  # path of the BDDL file


@functools.lru_cache(maxsize=1)
def task_table() -> dict[str, TaskInfo]:
    ensure_libero()
    from libero.libero import benchmark, get_libero_path

    bd = benchmark.get_benchmark_dict()
    table = {}
    for s in SUITES:
        with contextlib.redirect_stdout(io.StringIO()):  # LIBERO prints its task order per suite
            suite = bd[s]()
        for i in range(suite.n_tasks):
            t = suite.get_task(i)
            if t.name in table:
                raise RuntimeError(f"LIBERO task name {t.name!r} appears in {table[t.name].suite} and {s}")
            table[t.name] = TaskInfo(t.name, s, i, t.language,
                                     os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file))
    return table


@functools.lru_cache(maxsize=8)
def init_states(task: str) -> np.ndarray:
    """The suite's fixed initial states of `task`, (n, state_dim)."""
    ensure_libero()
    from libero.libero import benchmark

    info = task_table()[task]
    with contextlib.redirect_stdout(io.StringIO()):
        suite = benchmark.get_benchmark_dict()[info.suite]()
    return np.asarray(suite.get_task_init_states(info.index))


def _axis_angle(q_xyzw: np.ndarray) -> np.ndarray:
    """robosuite's quat2axisangle, for the official `ee_ori` key."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    w = np.clip(q[3], -1.0, 1.0)
    den = np.sqrt(1.0 - w * w)
    if den < 1e-8:
        return np.zeros(3)
    return q[:3] * 2.0 * np.arccos(w) / den


class LiberoEnv:
    """One LIBERO task: reset(seed) -> obs; step(action) -> (obs, success).

    `raw` is robosuite's last observation dict (what the scripted expert reads), `control` the
    LIBERO ControlEnv, `episode` counts resets so an expert knows when to re-plan.
    """

    def __init__(self, task: str, obs_mode: str = "state", image_size: int = 128):
        ensure_libero()
        import warnings

        warnings.filterwarnings("ignore")
        from libero.libero.envs.env_wrapper import ControlEnv

        self.info = task_table()[task]
        self.task, self.obs_mode = task, obs_mode
        if obs_mode == "image":
            self.control = ControlEnv(bddl_file_name=self.info.bddl, use_camera_obs=True, has_renderer=False,
                                      has_offscreen_renderer=True, camera_names=list(_CAMERAS.values()),
                                      camera_heights=image_size, camera_widths=image_size)
        else:
            self.control = ControlEnv(bddl_file_name=self.info.bddl, use_camera_obs=False, has_renderer=False,
                                      has_offscreen_renderer=False)
        self.control.seed(0)
        self.control.reset()
        m = self.control.sim.model
        self._objects = list(self.control.env.objects_dict)
        if len(self._objects) > MAX_OBJECTS:
            raise RuntimeError(f"{task}: {len(self._objects)} objects, the object vector holds {MAX_OBJECTS}")
        # joints of articulated fixtures (drawers, doors, knobs): their state decides Open/Close/TurnOn goals
        fixture_bodies = {m.body(f.root_body).id for f in self.control.env.fixtures_dict.values()}
        self._fixture_qadr = []
        for j in range(m.njnt):
            b = m.jnt_bodyid[j]
            while b not in fixture_bodies and b != 0:
                b = m.body_parentid[b]
            if b != 0 and m.jnt_type[j] in (2, 3):  # slide or hinge
                self._fixture_qadr.append(m.jnt_qposadr[j])
        self._fixture_qadr = self._fixture_qadr[:MAX_FIXTURE_JOINTS]
        self.raw: dict | None = None
        self.episode = 0

    def object_state(self, raw: dict) -> np.ndarray:
        v = np.zeros(OBJECT_DIM, dtype=np.float32)
        for i, name in enumerate(self._objects):
            o = PER_OBJECT * i
            v[o:o + 3] = raw[f"{name}_pos"]
            v[o + 3:o + 7] = raw[f"{name}_quat"]
            # the gripper-relative position makes the grasp geometry directly visible to the policy
            v[o + 7:o + 10] = raw[f"{name}_to_robot0_eef_pos"]
        q = self.control.sim.data.qpos
        f0 = PER_OBJECT * MAX_OBJECTS
        v[f0:f0 + len(self._fixture_qadr)] = q[self._fixture_qadr]
        return v

    def _obs(self, raw: dict) -> dict[str, np.ndarray]:
        """Observation in the official file layout (images as rendered, i.e. upside down)."""
        self.raw = raw
        ori = _axis_angle(raw["robot0_eef_quat"])
        obs = {"joint_states": raw["robot0_joint_pos"].astype(np.float32),
               "gripper_states": raw["robot0_gripper_qpos"].astype(np.float32),
               "ee_pos": raw["robot0_eef_pos"].astype(np.float32),
               "ee_ori": ori.astype(np.float32),
               "ee_states": np.concatenate([raw["robot0_eef_pos"], ori]).astype(np.float32)}
        if self.obs_mode == "image":
            for key, cam in _CAMERAS.items():
                obs[key] = raw[f"{cam}_image"]
        else:
            obs["object"] = self.object_state(raw)
        return obs

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        """seed below _EVAL_SEED (2e9): a freshly sampled layout from that seed (demos, checks);
        from it on: the fixed init state seed - _EVAL_SEED (evaluation)."""
        self.episode += 1
        if seed >= _EVAL_SEED:
            states = init_states(self.task)
            self.control.reset()
            raw = self.control.set_init_state(states[seed - _EVAL_SEED])
        else:
            self.control.seed(int(seed))
            raw = self.control.reset()
        for _ in range(SETTLE_STEPS):
            raw, *_ = self.control.step(NOOP)
        return self._obs(raw)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        raw, _, _, _ = self.control.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        return self._obs(raw), bool(self.control.check_success())

    def sim_state(self) -> np.ndarray:
        return self.control.sim.get_state().flatten()

    def close(self):
        self.control.close()


@BENCHMARKS.register("libero")
class LiberoBenchmark:
    name = "libero"
    action_dim = 7
    default_image_size = 128
    demo_action_noise = 0.1  # DART-style recording (limode.recording.record_task): demos that show recoveries
    light_envs = False  # ~1.9 GB each: rollout workers keep only the current task's envs
    # one env per rollout worker, its episodes one after another: building a LIBERO env costs
    # more than an episode, and lock-stepped envs would step one after another anyway
    lockstep_envs = 1
    default_split = "libero_object"

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(task_table())

    def check_task(self, task: str) -> None:
        table = task_table()
        if task not in table:
            import difflib

            close = difflib.get_close_matches(task, table, n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else ""
            raise ValueError(f"unknown LIBERO task {task!r}{hint} (names are LIBERO's task.name, "
                             f"e.g. 'pick_up_the_alphabet_soup_and_place_it_in_the_basket')")

    def suite_name(self, name: str) -> str:
        s = ALIASES.get(name, name)
        if s not in SUITES:
            raise ValueError(f"unknown LIBERO suite {name!r}; available: {', '.join(SUITES)} (libero_long = libero_10)")
        return s

    def split(self, name: str) -> tuple[str, ...]:
        s = self.suite_name(name)
        return tuple(t.name for t in sorted((t for t in task_table().values() if t.suite == s), key=lambda t: t.index))

    def instruction(self, task: str) -> str:
        self.check_task(task)
        return task_table()[task].language

    def max_steps(self, task: str) -> int:
        return MAX_STEPS[task_table()[task].suite]

    def file_obs_shapes(self, obs_mode: str, image_size: int) -> dict[str, tuple[int, ...]]:
        shapes = {"joint_states": (7,), "gripper_states": (2,), "ee_pos": (3,), "ee_ori": (3,)}
        if obs_mode == "image":
            shapes.update({k: (image_size, image_size, 3) for k in IMAGE_KEYS})
        else:
            shapes["object"] = (OBJECT_DIM,)
        return shapes

    def obs_shapes(self, obs_mode: str, image_size: int = 128) -> dict[str, tuple[int, ...]]:
        shapes = {"proprio": (12,)}
        if obs_mode == "image":
            shapes.update({k: (image_size, image_size, 3) for k in IMAGE_KEYS})
        else:
            shapes["object"] = (OBJECT_DIM,)
        return shapes

    def to_policy_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """File/env layout -> policy keys; works on any leading dims (one step, an episode, a batch)."""
        out = {"proprio": np.concatenate([obs["ee_pos"], obs["gripper_states"], obs["joint_states"]],
                                         axis=-1).astype(np.float32)}
        for k in IMAGE_KEYS:
            if k in obs:  # robosuite renders upside down (OpenGL origin): flip rows
                out[k] = np.ascontiguousarray(np.flip(obs[k], axis=-3))
        if "object" in obs:
            out["object"] = obs["object"]
        return out

    def make_env(self, task: str, obs_mode: str = "state", image_size: int = 128) -> LiberoEnv:
        self.check_task(task)
        return LiberoEnv(task, obs_mode, image_size)

    def expert(self, task: str):
        """Scripted expert: callable(env) -> action; re-plans from the BDDL goal at every new episode."""
        from limode.benchmarks.libero.experts import LiberoExpert, parse_goal

        goal = parse_goal(Path(task_table()[task].bddl).read_text())
        state = {"episode": None, "expert": None}

        def act(env: LiberoEnv) -> np.ndarray:
            if state["episode"] != env.episode:
                state["episode"], state["expert"] = env.episode, LiberoExpert(env.control, goal)
            return state["expert"].act(env.raw)

        return act

    def demo_seed(self, task: str, i: int) -> int:
        if not 0 <= i < _PER_TASK:
            raise ValueError(f"LIBERO demo seed index {i} of {task}: each task has {_PER_TASK:,} (0 to {_PER_TASK - 1:,})")
        return _DEMO_SEED + _PER_TASK * list(task_table()).index(task) + i

    def eval_seed(self, task: str, i: int) -> int:
        n = len(init_states(task))
        if not 0 <= i < n:
            raise ValueError(f"LIBERO evaluation index {i} of {task}: the task has {n} fixed init states (0 to {n - 1})")
        return _EVAL_SEED + i  # the i-th fixed init state

    def file_attrs(self, task: str) -> dict:
        """The official files' attributes: which BDDL problem, which instruction."""
        import json

        info = task_table()[task]
        return {"bddl_file_name": info.bddl,
                "problem_info": json.dumps({"problem_name": info.name, "domain_name": "robosuite",
                                            "language_instruction": info.language, "suite": info.suite}),
                "eval_seed_base": _EVAL_SEED}  # limode's: which seed scheme recorded the file

    def stale_demos(self, task: str, attrs: dict) -> str | None:
        """Before the evaluation seeds moved to 2e9, the demo seeds of the tasks at index >= 100 of
        the table (LIBERO-90's last 30) were read as evaluation seeds: those demos started from the
        fixed init states evaluation uses."""
        if "eval_seed_base" in attrs or self.demo_seed(task, _PER_TASK - 1) < _OLD_EVAL_SEED:
            return None
        return (f"recorded by an earlier limode whose demo layouts of {task} were LIBERO's evaluation init "
                f"states (demo seeds at or above {_OLD_EVAL_SEED:,})")

    def demo_filename(self, task: str) -> str:
        return f"{task}_demo.hdf5"  # the official datasets' naming

    def find_demo_file(self, data_dir: Path, task: str) -> Path:
        """Official datasets keep one folder per suite; generated ones sit flat in their folder."""
        name = self.demo_filename(task)
        nested = Path(data_dir) / task_table()[task].suite / name
        return nested if nested.exists() else Path(data_dir) / name

    def max_workers(self, wanted: int) -> int:
        """Worker processes that fit in the memory available now (~1.9 GB per env + headroom)."""
        try:
            avail = os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") / 2**30
        except (ValueError, OSError):
            return wanted
        return int(max(1, min(wanted, (avail - 2.0) // ENV_GB)))

    def read_demos(self, path: Path, obs_mode: str, image_size: int):
        """A demo file (ours or official) in policy layout; derives `object` from `states` when missing."""
        from limode.data.hdf5 import read_demos

        shapes = self.file_obs_shapes(obs_mode, image_size)
        need_object = obs_mode == "state" and not _has_obs_key(path, "object")
        if need_object:
            shapes.pop("object")
        demos = read_demos(path, shapes, self.action_dim)
        task = demos.task if demos.task in task_table() else path.name.removesuffix("_demo.hdf5")
        self.check_task(task)
        demos.task = task
        if need_object:
            missing = [i for i, e in enumerate(demos.episodes) if e.states is None]
            if missing:
                raise ValueError(f"{path}: state mode needs obs/object or data/demo_i/states; "
                                 f"demo_{missing[0]} has neither")
            env = LiberoEnv(task, "state")
            try:
                for ep in demos.episodes:
                    ep.obs["object"] = np.stack([_object_from_state(env, s) for s in ep.states])
            finally:
                env.close()
        for ep in demos.episodes:
            ep.obs = self.to_policy_obs(ep.obs)
        return demos


def _has_obs_key(path: Path, key: str) -> bool:
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return key in f["data/demo_0/obs"]
    except (OSError, KeyError):
        return False


def _object_from_state(env: LiberoEnv, state: np.ndarray) -> np.ndarray:
    raw = env.control.regenerate_obs_from_state(state)
    return env.object_state(raw)


def check_installed() -> None:
    try:
        ensure_libero()
        import libero.libero  # noqa: F401
    except ImportError as e:
        raise ImportError(f"LIBERO is not available ({e}); {INSTALL_HINT}") from None
