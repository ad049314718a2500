"""LeRobotDataset folders (v2.1 and v3.0 layouts), read and written without the `lerobot` package.

`lerobot` pins torch < 2.11, so it cannot share limode's environment; its format is plain files,
read here with pyarrow (parquet) and PyAV (mp4):

    meta/info.json          codebase_version, fps, features {name: {dtype, shape, names}},
                            data_path / video_path templates, chunks_size
    v2.1  meta/episodes.jsonl, meta/tasks.jsonl
          data/chunk-XXX/episode_XXXXXX.parquet           one episode per file
          videos/chunk-XXX/<video key>/episode_XXXXXX.mp4
    v3.0  meta/episodes/chunk-XXX/file-XXX.parquet         per-episode rows: length, tasks,
                                                          data/{chunk,file}_index, videos/<key>/...
          meta/tasks.parquet                              task string -> task_index
          data/chunk-XXX/file-XXX.parquet                 many episodes per file
          videos/<video key>/chunk-XXX/file-XXX.mp4       episodes back to back (from/to timestamps)

A dataset's features are mapped onto the benchmark's observation keys by `FEATURE_MAPS` (the
layout limode writes and the public LIBERO conversions); a task is found by its instruction.
Wrong or missing features raise an error that names them. `write_lerobot` writes limode's demos
as a v3.0 dataset (video features losslessly, libx264rgb at qp 0, so a round trip is exact).
"""
from __future__ import annotations

import os

import json
from pathlib import Path

import numpy as np

from limode.data.hdf5 import Demos, Episode
from limode.utils import atomic_write, read_json, write_json_atomic

# dataset feature -> limode observation key ("action" -> the actions), per known layout
FEATURE_MAPS: dict[str, dict[str, str]] = {
    # what write_lerobot writes: observation.<limode key>
    "limode": {},
    # LIBERO as converted by openpi (physical-intelligence/libero): image, wrist_image, state (8), actions
    "libero-openpi": {"image": "agentview_rgb", "wrist_image": "eye_in_hand_rgb", "state": "proprio",
                      "actions": "action"},
    # LIBERO on the LeRobot hub (v3.0 conversions): observation.images.*, observation.state (8), action
    "libero-lerobot": {"observation.images.image": "agentview_rgb", "observation.images.wrist_image": "eye_in_hand_rgb",
                       "observation.state": "proprio", "action": "action"},
}
_META_FEATURES = {"timestamp", "frame_index", "episode_index", "index", "task_index"}


def is_lerobot(path) -> bool:
    return path is not None and (Path(path) / "meta" / "info.json").is_file()


def _mapping(features: dict, wanted: dict[str, tuple], root: Path) -> dict[str, str]:
    """limode key (and "action") -> dataset feature."""
    own = {f"observation.{k}": k for k in wanted} | {"action": "action"}
    tried = []
    for name, table in [("limode", own)] + [(n, t) for n, t in FEATURE_MAPS.items() if t]:
        inv = {dst: src for src, dst in table.items() if src in features}
        need = set(wanted) | {"action"}
        if need <= set(inv):
            return {k: inv[k] for k in need}
        tried.append(f"{name}: missing {sorted(src for src, dst in table.items() if dst in need and src not in features)}")
    raise ValueError(f"{root}: LeRobot features {sorted(set(features) - _META_FEATURES)} do not give the observation "
                     f"keys {sorted(wanted)} and the actions; known layouts: " + "; ".join(tried))


def _check_shape(root: Path, feature: str, spec: dict, key: str, want: tuple) -> None:
    have = tuple(spec.get("shape", ()))
    if spec.get("dtype") in ("video", "image") and len(have) == 3 and have[-1] != 3 and have[0] == 3:
        have = (have[1], have[2], have[0])  # (C, H, W) in some conversions
    if have != tuple(want):
        raise ValueError(f"{root}: feature {feature!r} has shape {list(have)}, but the policy's {key!r} needs "
                         f"{list(want)}")


def _read_jsonl(path: Path) -> list[dict]:
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON-lines file ({e})") from None


def _decode_video(path: Path, start: float | None = None, end: float | None = None) -> np.ndarray:
    """RGB frames (N, H, W, 3) uint8 of an mp4, those with start <= time < end when given."""
    import av

    if not path.exists():
        raise FileNotFoundError(f"{path} not found (a video the dataset's meta/info.json names)")
    frames = []
    with av.open(str(path)) as c:
        stream = c.streams.video[0]
        if start:  # a v3.0 file holds many episodes: jump to the keyframe before this one's start
            c.seek(int(start / stream.time_base), stream=stream, backward=True, any_frame=False)
        for f in c.decode(stream):
            t = float(f.pts * stream.time_base) if f.pts is not None else None
            if start is not None and t is not None:
                if t < start - 1e-4:
                    continue
                if t >= end - 1e-4:
                    break
            frames.append(f.to_ndarray(format="rgb24"))
    return np.stack(frames) if frames else np.zeros((0, 0, 0, 3), np.uint8)


def _column(table, name: str, root: Path, where: str) -> np.ndarray:
    if name not in table.column_names:
        raise ValueError(f"{root}: {where} has no column {name!r} (has {table.column_names})")
    col = table.column(name).to_pylist()
    if col and isinstance(col[0], dict) and "bytes" in col[0]:  # an "image" feature: encoded frames
        from io import BytesIO

        from PIL import Image

        return np.stack([np.asarray(Image.open(BytesIO(c["bytes"])).convert("RGB")) for c in col])
    return np.asarray(col)


def read_lerobot(root, bench, obs_mode: str, image_size: int, tasks=None, per_task: int | None = None
                 ) -> dict[str, Demos]:
    """The dataset's episodes at `root`, grouped by benchmark task, in the policy's layout: of
    `tasks` only (None: all) and the first `per_task` of each (None: all); the others are not
    decoded."""
    import pyarrow.parquet as pq

    root = Path(root)
    info = read_json(root / "meta" / "info.json")
    version = str(info.get("codebase_version", ""))
    if not (version.startswith("v2") or version.startswith("v3")):
        raise ValueError(f"{root / 'meta' / 'info.json'}: codebase_version {version!r}; limode reads v2.x and v3.x")
    features = info.get("features")
    if not isinstance(features, dict):
        raise ValueError(f"{root / 'meta' / 'info.json'}: no 'features' map")
    wanted = bench.obs_shapes(obs_mode, image_size)
    src = _mapping(features, wanted, root)
    for key, shape in wanted.items():
        _check_shape(root, src[key], features[src[key]], key, shape)
    _check_shape(root, src["action"], features[src["action"]], "action", (bench.action_dim,))
    instruction_to_task = {bench.instruction(t): t for t in bench.tasks}
    videos = {k: f for k, f in src.items() if features[f].get("dtype") == "video"}

    def task_of(text: str) -> str:
        t = instruction_to_task.get(text, text if text in bench.tasks else None)
        if t is None:
            raise ValueError(f"{root}: task {text!r} is neither a {bench.name} task nor one's instruction")
        return t

    episodes: list[tuple[str, Episode]] = []
    counts: dict[str, int] = {}

    def wanted_episode(text: str) -> str | None:
        """The episode's task if it is to be read (counted), else None."""
        t = task_of(text)
        if (tasks is not None and t not in tasks) or (per_task is not None and counts.get(t, 0) >= per_task):
            return None
        counts[t] = counts.get(t, 0) + 1
        return t

    if version.startswith("v2"):
        task_names = {int(r["task_index"]): r["task"] for r in _read_jsonl(root / "meta" / "tasks.jsonl")}
        chunk = int(info.get("chunks_size", 1000))
        listed = _read_jsonl(root / "meta" / "episodes.jsonl")
        _check_total(root, info, len(listed), "meta/episodes.jsonl")
        for ep in listed:
            i = int(ep["episode_index"])
            path = root / info["data_path"].format(episode_chunk=i // chunk, episode_index=i)
            table = None
            if ep.get("tasks"):
                text = ep["tasks"][0]
            else:
                table = pq.read_table(path)
                text = task_names[int(_column(table, "task_index", root, str(path))[0])]
            task = wanted_episode(text)
            if task is None:
                continue
            table = table if table is not None else pq.read_table(path)
            obs = {k: _column(table, src[k], root, str(path)) for k in wanted if k not in videos}
            for k, f in videos.items():
                obs[k] = _decode_video(root / info["video_path"].format(episode_chunk=i // chunk, video_key=f,
                                                                        episode_index=i))
            episodes.append((task, _episode(root, f"episode {i}", obs, _column(table, src["action"], root, str(path)),
                                            wanted)))
    else:
        # tasks.parquet is a pandas frame: the task strings are its index, stored as a column
        tasks_table = pq.read_table(root / "meta" / "tasks.parquet")
        text_cols = [c for c in tasks_table.column_names if c != "task_index"]
        if "task_index" not in tasks_table.column_names or not text_cols:
            raise ValueError(f"{root / 'meta' / 'tasks.parquet'}: expected a task_index column and the task strings")
        task_names = dict(zip(tasks_table.column("task_index").to_pylist(),
                              tasks_table.column(text_cols[0]).to_pylist()))
        ep_files = sorted((root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not ep_files:
            raise ValueError(f"{root}: no meta/episodes/chunk-*/file-*.parquet (a v3.0 dataset's episode table)")
        data_cache: dict[Path, tuple] = {}  # data file -> (table, {episode: (first row, rows)})
        ep_tables = [pq.read_table(ef).to_pylist() for ef in ep_files]
        _check_total(root, info, sum(map(len, ep_tables)), "meta/episodes/")
        for rows in ep_tables:
            for ep in rows:
                i = int(ep["episode_index"])
                path = root / info["data_path"].format(chunk_index=ep["data/chunk_index"], file_index=ep["data/file_index"])
                if path not in data_cache:
                    full = pq.read_table(path)
                    ids, first, n = np.unique(full.column("episode_index").to_numpy(), return_index=True,
                                              return_counts=True)  # episodes are contiguous rows
                    data_cache[path] = (full, {int(e): (int(a), int(b)) for e, a, b in zip(ids, first, n)})
                full, spans = data_cache[path]
                if i not in spans:
                    raise ValueError(f"{root}: episode {i} has no rows in {path}")
                table = full.slice(*spans[i])
                text = ep["tasks"][0] if ep.get("tasks") else task_names[int(_column(table, "task_index", root,
                                                                                     str(path))[0])]
                task = wanted_episode(text)
                if task is None:
                    continue
                obs = {k: _column(table, src[k], root, str(path)) for k in wanted if k not in videos}
                for k, f in videos.items():
                    vp = root / info["video_path"].format(video_key=f, chunk_index=ep[f"videos/{f}/chunk_index"],
                                                          file_index=ep[f"videos/{f}/file_index"])
                    obs[k] = _decode_video(vp, ep[f"videos/{f}/from_timestamp"], ep[f"videos/{f}/to_timestamp"])
                episodes.append((task, _episode(root, f"episode {i}", obs,
                                                _column(table, src["action"], root, str(path)), wanted)))
    out: dict[str, Demos] = {}
    for task, ep in episodes:
        out.setdefault(task, Demos(task, bench.instruction(task), [])).episodes.append(ep)
    return out


def _check_total(root: Path, info: dict, listed: int, where: str) -> None:
    """info.json's total_episodes must be the number of episodes the episode table lists (a
    mismatch means a truncated copy or a hand-edited file)."""
    total = info.get("total_episodes")
    if total is not None and int(total) != listed:
        raise ValueError(f"{root / 'meta' / 'info.json'}: total_episodes is {total}, but {where} lists {listed} "
                         f"episodes (a partial copy of the dataset?)")


def _episode(root: Path, where: str, obs: dict, actions: np.ndarray, wanted: dict) -> Episode:
    L = len(actions)
    for k, v in obs.items():
        if len(v) != L:
            raise ValueError(f"{root}: {where}: {k!r} has {len(v)} frames for {L} actions")
        obs[k] = v.astype(np.uint8 if len(wanted[k]) == 3 else np.float32)
    return Episode(obs=obs, actions=np.asarray(actions, dtype=np.float32))


# ---------------------------------------------------------------------------------- writing
def write_lerobot(root, demos: dict[str, Demos], bench, fps: int = 20, robot_type: str | None = None) -> Path:
    """limode's demos as a v3.0 LeRobotDataset (one data file, one video file per camera). The
    folder must be new or empty; the dataset is written into a temporary sibling folder renamed to
    `root` once complete, so a failure (a missing video encoder, a full disk) leaves nothing."""
    import shutil

    root = Path(root)
    if root.exists() and any(root.iterdir()):
        raise ValueError(f"{root} is not empty; write a LeRobot dataset into a new folder (nothing is overwritten)")
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.writing-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        _write_lerobot(tmp, demos, bench, fps, robot_type)
        if root.exists():
            root.rmdir()  # empty (checked above)
        os.replace(tmp, root)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return root


def _write_lerobot(root: Path, demos: dict[str, Demos], bench, fps: int, robot_type: str | None) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    items = [(t, ep) for t, d in demos.items() for ep in d.episodes]
    if not items:
        raise ValueError("no episodes to write")
    first = items[0][1]
    keys = sorted(first.obs)
    video_keys = [k for k in keys if first.obs[k].ndim == 4]
    features = {f"observation.{k}": ({"dtype": "video", "shape": list(first.obs[k].shape[1:]),
                                      "names": ["height", "width", "channel"]} if k in video_keys else
                                     {"dtype": "float32", "shape": [int(first.obs[k].shape[1])], "names": None})
                for k in keys}
    features["action"] = {"dtype": "float32", "shape": [int(first.actions.shape[1])], "names": None}
    for name in ("timestamp",):
        features[name] = {"dtype": "float32", "shape": [1], "names": None}
    for name in ("frame_index", "episode_index", "index", "task_index"):
        features[name] = {"dtype": "int64", "shape": [1], "names": None}
    task_names = list(dict.fromkeys(bench.instruction(t) for t, _ in items))
    cols: dict[str, list] = {k: [] for k in features if features[k]["dtype"] != "video"}
    ep_rows, frames = [], {k: [] for k in video_keys}
    index = 0
    for e, (task, ep) in enumerate(items):
        L = len(ep)
        t0 = index / fps
        row = {"episode_index": e, "tasks": [bench.instruction(task)], "length": L, "data/chunk_index": 0,
               "data/file_index": 0, "dataset_from_index": index, "dataset_to_index": index + L}
        for k in video_keys:
            row.update({f"videos/observation.{k}/chunk_index": 0, f"videos/observation.{k}/file_index": 0,
                        f"videos/observation.{k}/from_timestamp": t0, f"videos/observation.{k}/to_timestamp": t0 + L / fps})
            frames[k].append(ep.obs[k])
        ep_rows.append(row)
        for k in keys:
            if k not in video_keys:
                cols[f"observation.{k}"] += [list(map(float, v)) for v in ep.obs[k].astype(np.float32)]
        cols["action"] += [list(map(float, a)) for a in ep.actions.astype(np.float32)]
        cols["timestamp"] += [i / fps for i in range(L)]
        cols["frame_index"] += list(range(L))
        cols["episode_index"] += [e] * L
        cols["index"] += list(range(index, index + L))
        cols["task_index"] += [task_names.index(bench.instruction(task))] * L
        index += L
    info = {"codebase_version": "v3.0", "robot_type": robot_type or bench.name, "total_episodes": len(items),
            "total_frames": index, "total_tasks": len(task_names), "chunks_size": 1000, "fps": fps,
            "splits": {"train": f"0:{len(items)}"}, "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4" if video_keys else None,
            "features": features, "written_by": "limode"}

    def parquet(path: Path, table) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as tmp:
            pq.write_table(table, str(tmp))

    schema_cols = {}
    for k, v in cols.items():
        if features[k]["dtype"] == "float32" and k != "timestamp":
            schema_cols[k] = pa.array(v, type=pa.list_(pa.float32()))
        elif k == "timestamp":
            schema_cols[k] = pa.array(v, type=pa.float32())
        else:
            schema_cols[k] = pa.array(v, type=pa.int64())
    parquet(root / "data" / "chunk-000" / "file-000.parquet", pa.table(schema_cols))
    parquet(root / "meta" / "episodes" / "chunk-000" / "file-000.parquet", pa.Table.from_pylist(ep_rows))
    tasks = pa.table({"task_index": pa.array(range(len(task_names)), pa.int64()), "task": task_names})
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [  # pandas reads "task" as the index
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None}]}
    parquet(root / "meta" / "tasks.parquet", tasks.replace_schema_metadata({"pandas": json.dumps(pandas_meta)}))
    for k in video_keys:
        _encode_video(root / "videos" / f"observation.{k}" / "chunk-000" / "file-000.mp4",
                      np.concatenate(frames[k]), fps)
    write_json_atomic(root / "meta" / "info.json", info)  # last: a folder with info.json is complete


def _encode_video(path: Path, frames: np.ndarray, fps: int) -> None:
    """Lossless RGB H.264 (libx264rgb, qp 0): frames decode back bit-exact."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_write(path) as tmp:
        with av.open(str(tmp), "w", format="mp4") as c:
            s = c.add_stream("libx264rgb", rate=fps, options={"qp": "0", "preset": "veryfast"})
            s.width, s.height, s.pix_fmt = frames.shape[2], frames.shape[1], "rgb24"
            for f in frames:
                for pkt in s.encode(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), format="rgb24")):
                    c.mux(pkt)
            for pkt in s.encode():
                c.mux(pkt)
