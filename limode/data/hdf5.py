"""Demonstrations in the LIBERO / robomimic hdf5 layout.

    data/                      attrs: instruction, task, benchmark, problem_info (JSON, LIBERO style),
                               bddl_file_name (LIBERO)
      demo_0/obs/<key>         (L, *shape) per observation key
      demo_0/actions           (L, A)
      demo_0/states            (L, S) flattened simulator states (LIBERO; optional)
      demo_1/ ...

The same reader opens official LIBERO files (their instruction lives in `problem_info`).
Files are written to a temporary sibling and renamed, so a crash never leaves a half file.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from limode.utils import atomic_write, require_space


@dataclass
class Episode:
    obs: dict[str, np.ndarray]  # key -> (L, *shape)
    actions: np.ndarray  # (L, A)
    states: np.ndarray | None = None  # (L, S) simulator states, when the benchmark has them

    def __len__(self) -> int:
        return len(self.actions)


@dataclass
class Demos:
    task: str
    instruction: str
    episodes: list[Episode]


RECORDED_BY = "limode"


def write_demos(path: Path, demos: Demos, benchmark: str, attrs: dict | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # uncompressed arrays at their size (gzip'd images are smaller): a full disk fails here, cleanly
    require_space(path, sum(a.nbytes for ep in demos.episodes for a in (*ep.obs.values(), ep.actions,
                                                                        *(() if ep.states is None else (ep.states,)))
                            if a.dtype != np.uint8))
    with atomic_write(path) as tmp, h5py.File(tmp, "w") as f:
        g = f.create_group("data")
        g.attrs["instruction"] = demos.instruction
        g.attrs["task"] = demos.task
        g.attrs["benchmark"] = benchmark
        g.attrs["problem_info"] = json.dumps({"language_instruction": demos.instruction})
        g.attrs["recorded_by"] = RECORDED_BY  # a file without it is a user's: never replaced
        for k, v in (attrs or {}).items():
            g.attrs[k] = v
        total = 0
        for i, ep in enumerate(demos.episodes):
            d = g.create_group(f"demo_{i}")
            d.attrs["num_samples"] = len(ep)
            for k, v in ep.obs.items():
                d.create_dataset(f"obs/{k}", data=v, compression="gzip" if v.dtype == np.uint8 else None)
            d.create_dataset("actions", data=ep.actions.astype(np.float32))
            if ep.states is not None:
                d.create_dataset("states", data=ep.states)
            total += len(ep)
        g.attrs["total"] = total


def read_demos(path: Path, obs_keys: dict[str, tuple[int, ...]] | None = None, action_dim: int | None = None) -> Demos:
    """Read a demo file, checking keys and shapes; errors name the file, the key and what was expected."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"demonstration file {path} does not exist (generate it with `limode demos`)")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise ValueError(f"{path}: not a readable hdf5 file ({e})") from None
    with f:
        if "data" not in f:
            raise ValueError(f"{path}: missing group 'data' (expected the LIBERO/robomimic layout data/demo_i/...)")
        g = f["data"]
        instruction = g.attrs.get("instruction")
        if instruction is None and "problem_info" in g.attrs:
            instruction = json.loads(g.attrs["problem_info"]).get("language_instruction")
        if instruction is None:
            raise ValueError(f"{path}: data has no 'instruction' or 'problem_info' attribute")
        names = sorted((k for k in g if k.startswith("demo_")), key=lambda k: int(k.split("_")[1]))
        if not names:
            raise ValueError(f"{path}: 'data' holds no demo_i groups")
        episodes = []
        for name in names:
            d = g[name]
            if "actions" not in d or "obs" not in d:
                raise ValueError(f"{path}: data/{name} lacks 'actions' or 'obs'")
            actions = d["actions"][()]
            if actions.ndim != 2 or (action_dim is not None and actions.shape[1] != action_dim):
                raise ValueError(f"{path}: data/{name}/actions has shape {actions.shape}; expected (L, {action_dim})")
            keys = obs_keys or {k: None for k in d["obs"]}
            obs = {}
            for k, shape in keys.items():
                if k not in d["obs"]:
                    raise ValueError(f"{path}: data/{name}/obs/{k} missing; file has {sorted(d['obs'])}")
                v = d["obs"][k][()]
                if shape is not None and tuple(v.shape[1:]) != tuple(shape):
                    raise ValueError(f"{path}: data/{name}/obs/{k} has per-step shape {v.shape[1:]}; expected {tuple(shape)}")
                if len(v) != len(actions):
                    raise ValueError(f"{path}: data/{name}/obs/{k} has {len(v)} steps but actions have {len(actions)}")
                obs[k] = v
            states = d["states"][()] if "states" in d else None
            episodes.append(Episode(obs, actions.astype(np.float32), states))
        task = str(g.attrs.get("task", path.stem))
    return Demos(task=task, instruction=str(instruction), episodes=episodes)


def count_demos(path: Path) -> int:
    """Number of demos in a readable file, 0 when absent or unreadable (used to resume)."""
    try:
        with h5py.File(path, "r") as f:
            return sum(1 for k in f["data"] if k.startswith("demo_"))
    except (OSError, KeyError):
        return 0


def recorded_by_limode(path: Path) -> bool:
    """Whether `path` is a demo file limode wrote (and may therefore re-record): it says so, or,
    written before that attribute existed, it has the `benchmark` and `action_noise` attributes
    limode always wrote (LIBERO's and robomimic's own files have neither)."""
    try:
        with h5py.File(path, "r") as f:
            return "data" in f and attrs_by_limode(f["data"].attrs)
    except OSError:
        return False


def attrs_by_limode(a) -> bool:
    """`recorded_by_limode` from a file's `data` attributes, already read."""
    return a.get("recorded_by") == RECORDED_BY or ("benchmark" in a and "action_noise" in a)
