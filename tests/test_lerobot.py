"""LeRobotDataset folders: the v3.0 writer round trip, a v2.1 layout the test writes, clear errors,
and pre-training from one through `--data-dir`."""
import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from limode.benchmarks import get_benchmark
from limode.cli import main
from limode.recording import load_task_demos
from limode.data.hdf5 import Demos, Episode
from limode.data.lerobot import _encode_video, is_lerobot, read_lerobot, write_lerobot

BENCH = get_benchmark("metaworld")
TASKS = ["reach-v3", "drawer-close-v3"]  # the smoke preset's base tasks


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """`limode demos --format lerobot` on real scripted Meta-World demos, and the hdf5 files behind it."""
    tmp = tmp_path_factory.mktemp("lerobot")
    cache = tmp / "cache"
    out = tmp / "dataset"
    import os

    old = os.environ.get("LIMODE_CACHE")
    os.environ["LIMODE_CACHE"] = str(cache)
    try:
        assert main(["demos", "--tasks", ",".join(TASKS), "--demos-per-task", "3", "--format", "lerobot",
                     "--out", str(out)]) == 0
    finally:
        if old is None:
            os.environ.pop("LIMODE_CACHE")
        else:
            os.environ["LIMODE_CACHE"] = old
    hdf5 = {t: next(cache.rglob(BENCH.demo_filename(t))) for t in TASKS}
    return out, load_task_demos(BENCH, hdf5, "state", 64, 3)


def test_demos_written_as_lerobot_read_back_equal(recorded):
    out, demos = recorded
    assert is_lerobot(out)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 6
    assert info["features"]["observation.object"]["shape"] == [35]
    back = read_lerobot(out, BENCH, "state", 64)
    assert sorted(back) == sorted(TASKS)
    for t in TASKS:
        assert back[t].instruction == BENCH.instruction(t) and len(back[t].episodes) == 3
        for a, b in zip(demos[t].episodes, back[t].episodes):
            np.testing.assert_array_equal(a.actions, b.actions)
            assert a.obs.keys() == b.obs.keys()
            for k in a.obs:
                np.testing.assert_array_equal(a.obs[k], b.obs[k])


def test_total_episodes_must_match_the_episode_table(recorded, tmp_path):
    import shutil

    out, _ = recorded
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    info = json.loads((copy / "meta" / "info.json").read_text())
    info["total_episodes"] = 500
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"info.json: total_episodes is 500, but meta/episodes/ lists 6 episodes"):
        read_lerobot(copy, BENCH, "state", 64)


def test_video_features_round_trip_bit_exact(tmp_path):
    rng = np.random.default_rng(0)

    def ep(L):
        return Episode(obs={"proprio": rng.normal(size=(L, 4)).astype(np.float32),
                            "corner_rgb": rng.integers(0, 256, (L, 16, 16, 3), dtype=np.uint8)},
                       actions=rng.uniform(-1, 1, (L, 4)).astype(np.float32))

    demos = {"reach-v3": Demos("reach-v3", BENCH.instruction("reach-v3"), [ep(5), ep(7)]),
             "push-v3": Demos("push-v3", BENCH.instruction("push-v3"), [ep(4)])}
    write_lerobot(tmp_path / "d", demos, BENCH)
    assert (tmp_path / "d" / "videos" / "observation.corner_rgb" / "chunk-000" / "file-000.mp4").exists()
    back = read_lerobot(tmp_path / "d", BENCH, "image", 16)
    for t, d in demos.items():
        for a, b in zip(d.episodes, back[t].episodes):
            np.testing.assert_array_equal(a.obs["corner_rgb"], b.obs["corner_rgb"])
            np.testing.assert_array_equal(a.obs["proprio"], b.obs["proprio"])
            np.testing.assert_array_equal(a.actions, b.actions)
    with pytest.raises(ValueError, match="not empty"):
        write_lerobot(tmp_path / "d", demos, BENCH)


def _write_v21(root, episodes, state_key="observation.state", image_key="observation.images.image"):
    """A LeRobot v2.1 folder as LeRobot writes it: one parquet and one mp4 per episode, JSON-lines meta."""
    (root / "meta").mkdir(parents=True)
    features = {state_key: {"dtype": "float32", "shape": [4], "names": None},
                "extra": {"dtype": "float32", "shape": [35], "names": None},
                image_key: {"dtype": "video", "shape": [16, 16, 3], "names": ["height", "width", "channel"]},
                "action": {"dtype": "float32", "shape": [4], "names": None},
                "timestamp": {"dtype": "float32", "shape": [1]}, "frame_index": {"dtype": "int64", "shape": [1]},
                "episode_index": {"dtype": "int64", "shape": [1]}, "index": {"dtype": "int64", "shape": [1]},
                "task_index": {"dtype": "int64", "shape": [1]}}
    info = {"codebase_version": "v2.1", "fps": 10, "chunks_size": 1000, "features": features,
            "data_path": "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
            "video_path": "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"}
    (root / "meta" / "info.json").write_text(json.dumps(info))
    texts = sorted({BENCH.instruction(t) for t, _ in episodes})
    (root / "meta" / "tasks.jsonl").write_text("".join(json.dumps({"task_index": i, "task": t}) + "\n"
                                                      for i, t in enumerate(texts)))
    lines = []
    for i, (task, e) in enumerate(episodes):
        L = len(e.actions)
        lines.append(json.dumps({"episode_index": i, "tasks": [BENCH.instruction(task)], "length": L}) + "\n")
        path = root / "data" / "chunk-000" / f"episode_{i:06d}.parquet"
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({state_key: pa.array(e.obs["proprio"].tolist(), pa.list_(pa.float32())),
                                 "extra": pa.array(e.obs["object"].tolist(), pa.list_(pa.float32())),
                                 "action": pa.array(e.actions.tolist(), pa.list_(pa.float32())),
                                 "timestamp": pa.array(np.arange(L) / 10, pa.float32()),
                                 "frame_index": np.arange(L), "episode_index": np.full(L, i),
                                 "index": np.arange(L), "task_index": np.full(L, texts.index(BENCH.instruction(task)))}),
                       path)
        _encode_video(root / "videos" / "chunk-000" / image_key / f"episode_{i:06d}.mp4", e.obs["img"], 10)
    (root / "meta" / "episodes.jsonl").write_text("".join(lines))


def test_a_v21_dataset_is_read_through_the_feature_map(tmp_path, monkeypatch):
    """A v2.1 folder whose features follow the LeRobot hub's LIBERO naming (observation.state,
    observation.images.image, action) maps onto the policy's keys; a missing or misshapen
    feature is named in the error."""
    from limode.data import lerobot

    rng = np.random.default_rng(1)
    eps = [("push-v3", Episode(obs={"proprio": rng.normal(size=(L, 4)).astype(np.float32),
                                    "object": rng.normal(size=(L, 35)).astype(np.float32),
                                    "img": rng.integers(0, 256, (L, 16, 16, 3), dtype=np.uint8)},
                               actions=rng.uniform(-1, 1, (L, 4)).astype(np.float32))) for L in (6, 3)]
    _write_v21(tmp_path / "v21", eps)
    # Meta-World's state policy needs "object": map this dataset's "extra" feature onto it
    monkeypatch.setitem(lerobot.FEATURE_MAPS, "test", {"observation.state": "proprio", "extra": "object",
                                                       "action": "action"})
    back = read_lerobot(tmp_path / "v21", BENCH, "state", 64)
    assert list(back) == ["push-v3"] and len(back["push-v3"].episodes) == 2
    for (_, a), b in zip(eps, back["push-v3"].episodes):
        np.testing.assert_array_equal(a.obs["proprio"], b.obs["proprio"])
        np.testing.assert_array_equal(a.obs["object"], b.obs["object"])
        np.testing.assert_array_equal(a.actions, b.actions)
    monkeypatch.delitem(lerobot.FEATURE_MAPS, "test")
    with pytest.raises(ValueError, match="do not give the observation keys.*'object'"):
        read_lerobot(tmp_path / "v21", BENCH, "state", 64)
    info = json.loads((tmp_path / "v21" / "meta" / "info.json").read_text())
    info["features"]["observation.state"]["shape"] = [8]
    (tmp_path / "v21" / "meta" / "info.json").write_text(json.dumps(info))
    monkeypatch.setitem(lerobot.FEATURE_MAPS, "test", {"observation.state": "proprio", "extra": "object",
                                                       "action": "action"})
    with pytest.raises(ValueError, match=r"'observation.state' has shape \[8\], but the policy's 'proprio' needs \[4\]"):
        read_lerobot(tmp_path / "v21", BENCH, "state", 64)


def test_pretrain_reads_a_lerobot_dataset_through_data_dir(recorded, tmp_path):
    out, _ = recorded
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    assert main(["pretrain", "--preset", "smoke", "--data-dir", str(out), "--out", str(tmp_path / "run")]) == 0
    assert (tmp_path / "run" / "pretrain" / "dymoes-seed0" / "model.safetensors").exists()
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # the user's dataset is left as it was
    assert main(["pretrain", "--preset", "smoke", "--data-dir", str(out), "--tasks", "push-v3",
                 "--out", str(tmp_path / "run2")]) == 2  # a task the dataset lacks: a clear error


def test_a_failed_write_leaves_no_partial_dataset(tmp_path):
    """The video encoder refusing the frames (4 channels) after the parquet files are written: the
    folder is left as it was (absent), no temporary folder stays, and the same folder then works."""
    rng = np.random.default_rng(0)

    def ep(channels):
        return Episode(obs={"proprio": rng.normal(size=(5, 4)).astype(np.float32),
                            "corner_rgb": rng.integers(0, 256, (5, 16, 16, channels), dtype=np.uint8)},
                       actions=rng.uniform(-1, 1, (5, 4)).astype(np.float32))

    bad = {"reach-v3": Demos("reach-v3", BENCH.instruction("reach-v3"), [ep(4)])}
    with pytest.raises(Exception):
        write_lerobot(tmp_path / "d", bad, BENCH)
    assert list(tmp_path.iterdir()) == []
    good = {"reach-v3": Demos("reach-v3", BENCH.instruction("reach-v3"), [ep(3)])}
    write_lerobot(tmp_path / "d", good, BENCH)
    assert [p.name for p in tmp_path.iterdir()] == ["d"] and (tmp_path / "d" / "meta" / "info.json").exists()
