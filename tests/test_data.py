import h5py
import numpy as np
import pytest

from limode.data import Demos, Episode, WindowDataset, read_demos, write_demos


def _demos(n=2, L=6):
    rng = np.random.default_rng(0)
    eps = [Episode({"proprio": rng.normal(size=(L + i, 4)).astype(np.float32),
                    "object": rng.normal(size=(L + i, 35)).astype(np.float32)},
                   rng.uniform(-1, 1, size=(L + i, 4)).astype(np.float32)) for i in range(n)]
    return Demos("push-v3", "push the puck to the goal", eps)


SHAPES = {"proprio": (4,), "object": (35,)}


def test_hdf5_round_trip_in_libero_layout(tmp_path):
    p = tmp_path / "push-v3.hdf5"
    d = _demos()
    write_demos(p, d, "metaworld")
    with h5py.File(p) as f:  # the robomimic / LIBERO layout
        assert f["data/demo_1/obs/object"].shape == (7, 35)
        assert f["data/demo_0/actions"].shape == (6, 4)
        assert "language_instruction" in f["data"].attrs["problem_info"]
    back = read_demos(p, SHAPES, 4)
    assert back.instruction == d.instruction and back.task == "push-v3"
    for a, b in zip(d.episodes, back.episodes):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.obs["object"], b.obs["object"])
    assert not list(tmp_path.glob(".*tmp"))  # nothing half-written left behind


def test_bad_demo_files_give_clear_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.hdf5"):
        read_demos(tmp_path / "missing.hdf5")
    bad = tmp_path / "corrupt.hdf5"
    bad.write_bytes(b"not an hdf5 file at all")
    with pytest.raises(ValueError, match="corrupt.hdf5"):
        read_demos(bad)
    p = tmp_path / "ok.hdf5"
    write_demos(p, _demos(), "metaworld")
    with pytest.raises(ValueError, match=r"obs/corner_rgb missing"):
        read_demos(p, {"proprio": (4,), "corner_rgb": (64, 64, 3)})
    with pytest.raises(ValueError, match=r"obs/object has per-step shape \(35,\); expected \(30,\)"):
        read_demos(p, {"proprio": (4,), "object": (30,)})
    with pytest.raises(ValueError, match=r"actions has shape \(6, 4\); expected \(L, 7\)"):
        read_demos(p, SHAPES, 7)


def test_windows_pad_with_the_first_frame_and_mark_it_invalid():
    d = _demos(n=2, L=3)  # episodes of 3 and 4 steps
    ds = WindowDataset([d], np.ones((1, 5), np.float32), history=4, obs_keys=["proprio", "object"])
    assert len(ds) == 7
    b = ds.batch(np.array([0, 2, 6]))
    assert b["obs"]["proprio"].shape == (3, 4, 4) and b["lang"].shape == (3, 5)
    assert b["valid"].tolist() == [[False, False, False, True], [False, True, True, True], [True] * 4]
    ep0 = d.episodes[0].obs["proprio"]
    np.testing.assert_array_equal(b["obs"]["proprio"][1].numpy(), ep0[[0, 0, 1, 2]])
    np.testing.assert_array_equal(b["actions"][2].numpy(), d.episodes[1].actions)  # never crosses episodes


def test_a_users_demo_files_are_never_replaced(tmp_path):
    """In a --data-dir, a file limode did not write (a user's own, an official dataset) that holds
    too few demos, or is not readable, is an error naming it, and stays byte for byte as it was;
    limode's own files there stay resumable."""
    import os

    from limode.recording import ensure_demos

    user = tmp_path / "push-v3.hdf5"
    write_demos(user, _demos(2), "metaworld", {"source": "my robot"})
    with h5py.File(user, "a") as f:
        del f["data"].attrs["recorded_by"]  # as a file from elsewhere has it
    broken = tmp_path / "reach-v3.hdf5"
    broken.write_bytes(b"\x89HDF\r\n\x1a\n" + b"\0" * 64)  # a truncated hdf5 header
    before = {p: (p.read_bytes(), os.stat(p).st_mtime_ns) for p in (user, broken)}
    with pytest.raises(ValueError, match=r"push-v3.hdf5 holds 2 demos, fewer than the 3 .* not replaced"):
        ensure_demos("metaworld", ["push-v3"], 3, data_dir=tmp_path, action_noise=0.0, writable=True)
    with pytest.raises(ValueError, match=r"reach-v3.hdf5: not a readable hdf5 file"):
        ensure_demos("metaworld", ["reach-v3"], 3, data_dir=tmp_path, action_noise=0.0, writable=True)
    assert {p: (p.read_bytes(), os.stat(p).st_mtime_ns) for p in (user, broken)} == before
    # enough demos: the user's file is used as it is
    assert ensure_demos("metaworld", ["push-v3"], 2, data_dir=tmp_path, action_noise=0.0) == {"push-v3": user}
    ours = tmp_path / "own" / "push-v3.hdf5"
    write_demos(ours, _demos(2), "metaworld", {"action_noise": 0.0})
    from limode.data.hdf5 import recorded_by_limode

    older = tmp_path / "old" / "push-v3.hdf5"  # limode's own, from before `recorded_by`
    write_demos(older, _demos(2), "metaworld", {"action_noise": 0.0})
    with h5py.File(older, "a") as f:
        del f["data"].attrs["recorded_by"]
    assert recorded_by_limode(ours) and recorded_by_limode(older) and not recorded_by_limode(user)


def test_a_data_dir_is_read_never_written_into(tmp_path, capsys):
    """`--data-dir` is input: a folder that lacks a task's demos, or is neither hdf5 demos nor a
    LeRobot dataset (here: a LeRobot folder without meta/info.json), is an error naming it, and
    nothing is recorded into it."""
    import os

    from limode.cli import main

    folder = tmp_path / "my_dataset"
    (folder / "data" / "chunk-000").mkdir(parents=True)
    (folder / "data" / "chunk-000" / "episode_000000.parquet").write_bytes(b"PAR1")
    before = sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*"))
    assert main(["pretrain", "--preset", "smoke", "--data-dir", str(folder), "--out", str(tmp_path / "run")]) == 2
    err = capsys.readouterr().err
    assert "not a LeRobot dataset (no meta/info.json)" in err and "never written into" in err
    assert sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*")) == before
    # a folder of hdf5 demos that lacks one task: named, nothing recorded
    write_demos(folder / "reach-v3.hdf5", _demos(2), "metaworld", {"action_noise": 0.1})
    before = sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*"))
    assert main(["pretrain", "--preset", "smoke", "--data-dir", str(folder), "--out", str(tmp_path / "run2")]) == 2
    assert "lacks 10 demos of reach-v3, drawer-close-v3" in capsys.readouterr().err  # reach-v3 has too few
    assert sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*")) == before
    assert not os.path.exists(tmp_path / "run2" / "pretrain")
    # enough of one task: `limode pretrain` still wants every task it names; a run's pre-training
    # (strict=False) uses the one and leaves out, by name, the task the folder has no file of
    from limode.recording import ensure_demos

    (folder / "reach-v3.hdf5").unlink()
    write_demos(folder / "reach-v3.hdf5", _demos(10), "metaworld", {"action_noise": 0.1})
    before = sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*"))
    assert main(["pretrain", "--preset", "smoke", "--data-dir", str(folder), "--out", str(tmp_path / "run3")]) == 2
    assert "lacks 10 demos of drawer-close-v3;" in capsys.readouterr().err
    told = []
    paths = ensure_demos("metaworld", ["reach-v3", "drawer-close-v3"], 10, data_dir=folder, strict=False,
                         progress=told.append)
    assert list(paths) == ["reach-v3"] and [r["task"] for r in told] == ["drawer-close-v3"]
    assert "no demos of it in --data-dir" in told[0]["error"]
    assert sorted((str(p), p.stat().st_mtime_ns) for p in folder.rglob("*")) == before
