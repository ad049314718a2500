"""Meta-World (metaworld==3.1.1): the fast embedded benchmark.

Tasks are the MT50 v3 environments; `CW10` is the Continual-World sequence used for lifelong
learning and the other 40 are the base tasks for pre-training. Every episode is a fresh layout
drawn from a seed (`_freeze_rand_vec=False`, `seeded_rand_vec=True`, `seed(s)`), so demos and
evaluation use disjoint seed ranges. The simulator is imported lazily.

Observations (39-d raw vector): "proprio" = hand xyz + gripper [0:4]; "object" = object poses,
the previous frame and the goal [4:39]; with obs_mode="image" also "corner_rgb" (H, W, 3) uint8
from the corner camera, rendered with shadows/reflections/MSAA off and flipped upright.
"""
from __future__ import annotations

import functools
import os
import threading
import warnings

import numpy as np

from limode.benchmarks import BENCHMARKS

MT50 = (
    "assembly-v3", "basketball-v3", "bin-picking-v3", "box-close-v3", "button-press-topdown-v3",
    "button-press-topdown-wall-v3", "button-press-v3", "button-press-wall-v3", "coffee-button-v3",
    "coffee-pull-v3", "coffee-push-v3", "dial-turn-v3", "disassemble-v3", "door-close-v3", "door-lock-v3",
    "door-open-v3", "door-unlock-v3", "hand-insert-v3", "drawer-close-v3", "drawer-open-v3",
    "faucet-open-v3", "faucet-close-v3", "hammer-v3", "handle-press-side-v3", "handle-press-v3",
    "handle-pull-side-v3", "handle-pull-v3", "lever-pull-v3", "pick-place-wall-v3", "pick-out-of-hole-v3",
    "pick-place-v3", "plate-slide-v3", "plate-slide-side-v3", "plate-slide-back-v3",
    "plate-slide-back-side-v3", "peg-insert-side-v3", "peg-unplug-side-v3", "soccer-v3", "stick-push-v3",
    "stick-pull-v3", "push-v3", "push-wall-v3", "push-back-v3", "reach-v3", "reach-wall-v3",
    "shelf-place-v3", "sweep-into-v3", "sweep-v3", "window-open-v3", "window-close-v3",
)
CW10 = ("hammer-v3", "push-wall-v3", "faucet-close-v3", "push-back-v3", "stick-pull-v3",
        "handle-press-side-v3", "push-v3", "shelf-place-v3", "window-close-v3", "peg-unplug-side-v3")
BASE_TASKS = tuple(t for t in MT50 if t not in CW10)

INSTRUCTIONS = {
    "assembly-v3": "pick up the nut and place it onto the peg",
    "basketball-v3": "dunk the basketball into the basket",
    "bin-picking-v3": "grasp the puck from one bin and place it into the other bin",
    "box-close-v3": "grasp the lid and close the box with it",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "bypass the wall and press the button from the top",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "bypass the wall and press the button",
    "coffee-button-v3": "push the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "rotate the dial one full turn",
    "disassemble-v3": "pick the nut out of the peg",
    "door-close-v3": "close the door with its revolving joint",
    "door-lock-v3": "lock the door by rotating the lock clockwise",
    "door-open-v3": "open the door with its revolving joint",
    "door-unlock-v3": "unlock the door by rotating the lock counter-clockwise",
    "hand-insert-v3": "insert the gripper into the hole",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-open-v3": "rotate the faucet counter-clockwise",
    "faucet-close-v3": "rotate the faucet clockwise",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down sideways",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up sideways",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick the puck, bypass the wall and place the puck at the goal",
    "pick-out-of-hole-v3": "pick the puck up out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-back-v3": "slide the plate out of the cabinet",
    "plate-slide-back-side-v3": "slide the plate sideways out of the cabinet",
    "peg-insert-side-v3": "insert the peg sideways into the hole",
    "peg-unplug-side-v3": "unplug the peg sideways",
    "soccer-v3": "kick the soccer ball into the goal",
    "stick-push-v3": "grasp the stick and push the box with it",
    "stick-pull-v3": "grasp the stick and pull the box with it",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "bypass the wall and push the puck to the goal",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "bypass the wall and reach the goal position",
    "shelf-place-v3": "pick up the puck and place it onto the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "push the window open",
    "window-close-v3": "push the window closed",
}

IMAGE_KEY = "corner_rgb"
_DEMO_SEED, _EVAL_SEED, _PER_TASK = 0, 10_000_000, 100_000  # disjoint ranges: demos never share a layout with evaluation


_MT1: dict = {}
_MT1_LOCK = threading.Lock()


def _mt1(task: str):
    """Meta-World's MT1 benchmark object of `task`, built once per process. Building one seeds and
    draws from NumPy's global RNG, so two threads building at once corrupt each other's draws
    ("Only generated 49 unique goals"): built under a lock."""
    with _MT1_LOCK:
        if task not in _MT1:
            import metaworld

            _MT1[task] = metaworld.MT1(task, seed=0)
        return _MT1[task]


def _touching_object(self, object_geom_id: int) -> bool:
    """Meta-World's `SawyerXYZEnv.touching_object` (each finger pad in contact with the object,
    with a positive summed contact force on each), read from MuJoCo's contact arrays instead of
    a Python loop that builds one struct per contact, twice per step: the same contacts, their
    forces summed in the same order, so the same result (tested step by step). Its reward
    functions (push, push-wall, push-back, stick-pull, shelf-place, ...) call it every step."""
    c, efc = self.data.contact, self.data.efc_force  # arrays over the data.ncon contacts
    g1, g2 = c.geom1, c.geom2
    on_object = (g1 == object_geom_id) | (g2 == object_geom_id)

    def force(pad: int):
        return sum(efc[a] for a in c.efc_address[on_object & ((g1 == pad) | (g2 == pad))])

    left, right = force(self.data.geom("leftpad_geom").id), force(self.data.geom("rightpad_geom").id)
    return 0 < left and 0 < right


class MetaWorldEnv:
    """One Meta-World task behind a small, simulator-agnostic interface.

    reset(seed) -> obs dict; step(action) -> (obs dict, success: bool). `raw` is the 39-d vector
    the scripted expert reads.
    """

    def __init__(self, task: str, obs_mode: str = "state", image_size: int = 64):
        check_task(task)
        os.environ.setdefault("MUJOCO_GL", "egl")
        # Mesa's llvmpipe rasterises in the calling thread: its worker threads make a frame slower
        # here, not faster (the frames are bit-identical; docs/speed.md)
        os.environ.setdefault("LP_NUM_THREADS", "0")
        warnings.filterwarnings("ignore", module="gymnasium")
        kw = {}
        if obs_mode == "image":
            kw = dict(render_mode="rgb_array", camera_name="corner", width=image_size, height=image_size)
        # Meta-World's own lower-level API (what gym.make("Meta-World/MT1") wraps): the MT1
        # benchmark object is built once per task and process, since building it (sampling its 50
        # task variations) costs several times what the env does; episodes are the same
        bench = _mt1(task)
        u = self.env = bench.train_classes[task](**kw)
        u.set_task(bench.train_tasks[0])  # Meta-World requires a task before stepping
        u._freeze_rand_vec = False  # a fresh layout per reset ...
        u.seeded_rand_vec = True  # ... drawn from the env's own seeded RNG
        u.touching_object = functools.partial(_touching_object, u)  # a partial pickles with the env
        if obs_mode == "image":  # fast render: no shadow-map, reflection or MSAA passes (llvmpipe)
            m = u.model
            m.light_castshadow[:] = 0
            m.mat_reflectance[:] = 0
            m.vis.quality.offsamples = 0
        self.task, self.obs_mode = task, obs_mode
        self.raw: np.ndarray | None = None

    def _obs(self, raw: np.ndarray) -> dict[str, np.ndarray]:
        self.raw = raw
        obs = {"proprio": raw[0:4].astype(np.float32), "object": raw[4:39].astype(np.float32)}
        if self.obs_mode == "image":
            obs[IMAGE_KEY] = np.ascontiguousarray(np.flipud(self.env.render()))  # corner camera renders upside down
        return obs

    def reset(self, seed: int) -> dict[str, np.ndarray]:
        self.env.seed(int(seed))
        raw, _ = self.env.reset()
        return self._obs(raw)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        raw, _, _, _, info = self.env.step(np.clip(np.asarray(action, dtype=np.float64), -1.0, 1.0))
        return self._obs(raw), bool(info["success"] > 0.5)

    def close(self):
        self.env.close()


@BENCHMARKS.register("metaworld")
class MetaWorldBenchmark:
    name = "metaworld"
    tasks = MT50
    action_dim = 4
    default_image_size = 64
    # DART-style recording (limode.recording.record_task): demos that show recoveries
    demo_action_noise = 0.1
    light_envs = True  # ~100 MB each: rollout workers keep every task's envs
    lockstep_envs = 1 << 30  # so every episode of a worker's chunk runs in lock-step
    default_split = "cw10"

    def max_steps(self, task: str) -> int:
        return 500  # Meta-World's max_path_length

    def check_task(self, task: str) -> None:
        check_task(task)

    def split(self, name: str) -> tuple[str, ...]:
        splits = {"cw10": CW10, "base": BASE_TASKS, "mt50": MT50}
        if name not in splits:
            raise ValueError(f"unknown Meta-World split {name!r}; available: {', '.join(splits)}")
        return splits[name]

    def instruction(self, task: str) -> str:
        check_task(task)
        return INSTRUCTIONS[task]

    def obs_shapes(self, obs_mode: str, image_size: int = 64) -> dict[str, tuple[int, ...]]:
        shapes = {"proprio": (4,), "object": (35,)}
        if obs_mode == "image":
            return {"proprio": (4,), IMAGE_KEY: (image_size, image_size, 3)}
        return shapes

    def file_obs_shapes(self, obs_mode: str, image_size: int = 64) -> dict[str, tuple[int, ...]]:
        return self.obs_shapes(obs_mode, image_size)  # files hold the policy's keys as they are

    def to_policy_obs(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return obs

    def read_demos(self, path, obs_mode: str, image_size: int):
        from limode.data.hdf5 import read_demos

        return read_demos(path, self.obs_shapes(obs_mode, image_size), self.action_dim)

    def file_attrs(self, task: str) -> dict:
        return {}

    def stale_demos(self, task: str, attrs: dict) -> str | None:
        return None  # its seed ranges have not changed

    def demo_filename(self, task: str) -> str:
        return f"{task}.hdf5"

    def find_demo_file(self, data_dir, task: str):
        from pathlib import Path

        return Path(data_dir) / self.demo_filename(task)

    def max_workers(self, wanted: int) -> int:
        return wanted

    def make_env(self, task: str, obs_mode: str = "state", image_size: int = 64) -> MetaWorldEnv:
        return MetaWorldEnv(task, obs_mode, image_size)

    def expert(self, task: str):
        """Scripted expert: callable(env) -> action, reading the env's raw observation."""
        check_task(task)
        from metaworld.policies import ENV_POLICY_MAP

        pol = ENV_POLICY_MAP[task]()
        return lambda env: np.clip(pol.get_action(env.raw), -1.0, 1.0)

    def demo_seed(self, task: str, i: int) -> int:
        return _DEMO_SEED + _PER_TASK * MT50.index(task) + _seed_index(task, i)

    def eval_seed(self, task: str, i: int) -> int:
        return _EVAL_SEED + _PER_TASK * MT50.index(task) + _seed_index(task, i)


def _seed_index(task: str, i: int) -> int:
    if not 0 <= i < _PER_TASK:
        raise ValueError(f"Meta-World seed index {i} of {task}: each task has {_PER_TASK:,} (0 to {_PER_TASK - 1:,})")
    return i


def check_task(task: str) -> None:
    if task not in INSTRUCTIONS:
        import difflib

        close = difflib.get_close_matches(task, MT50, n=3)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise ValueError(f"unknown Meta-World task {task!r}{hint} (tasks are the MT50 v3 names, e.g. 'push-v3')")
