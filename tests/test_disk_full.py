"""A full or read-only filesystem ends a run in one line naming the file and what to do (exit 2,
no traceback, nothing half-written), never in a changed experiment. Real small tmpfs mounts."""
import os
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest


@contextmanager
def tmpfs(path: Path, size: str, read_only: bool = False):
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if read_only else "")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip()})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


def limode(args, env=None, cwd=None):
    e = {**os.environ, "MUJOCO_GL": "egl", **(env or {})}
    return subprocess.run([sys.executable, "-W", "ignore", "-m", "limode", *args], capture_output=True, text=True,
                          env=e, cwd=cwd, timeout=600)


def _one_line_error(r) -> str:
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr, r.stderr[-2000:]
    err = [line for line in r.stderr.splitlines() if line.startswith("limode run: error:")]
    assert len(err) == 1, r.stderr[-2000:]
    return err[0]


def test_a_full_demo_cache_is_an_error_not_a_task_left_out(tmp_path):
    with tmpfs(tmp_path / "cache", "64k") as cache:
        r = limode(["run", "--preset", "smoke", "--out", str(tmp_path / "run")], env={"LIMODE_CACHE": str(cache)})
        line = _one_line_error(r)
        assert "No space left on device" in line and ".hdf5" in line
        assert not (tmp_path / "run" / "results.json").exists()  # no run that trained on fewer base tasks
        assert not list(cache.rglob("*.tmp"))  # nothing half-written left in the cache


def test_a_full_run_directory_names_the_file_and_the_resume_command(tmp_path):
    with tmpfs(tmp_path / "small", "64k") as small:
        out = small / "run"
        r = limode(["run", "--preset", "smoke", "--out", str(out)])
        line = _one_line_error(r)
        assert "No space left on device" in line and f"limode run --resume {out}" in line
        assert not list(out.rglob("*.tmp")) and not list(out.rglob("model.safetensors"))
        assert not (out / "results.json").exists()


def test_a_read_only_out_is_one_line(tmp_path):
    with tmpfs(tmp_path / "ro", "64k", read_only=True) as ro:
        r = limode(["run", "--preset", "smoke", "--out", str(ro / "run")])
        line = _one_line_error(r)
        assert "Read-only file system" in line and "--out" in line
