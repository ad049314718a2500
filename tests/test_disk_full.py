"""A full or read-only filesystem ends a run in one line naming the file and what to do (exit 2,
no traceback, nothing half-written), never in a changed experiment. Real small tmpfs mounts."""
import errno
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


def _fill(folder: Path) -> None:
    """Write into `folder` until its filesystem has 0 bytes free."""
    fd = os.open(folder / "filler", os.O_WRONLY | os.O_CREAT)
    try:
        while True:
            os.write(fd, b"\0" * 4096)
    except OSError as e:
        assert e.errno == errno.ENOSPC, e
    finally:
        os.close(fd)


def test_at_0_bytes_free_the_error_names_the_lock_and_leaves_nothing(tmp_path):
    """A real full filesystem: the lock file can be created but not written. The error names it,
    and neither it nor the new run directory stays behind."""
    with tmpfs(tmp_path / "full", "16k") as full:
        _fill(full)
        out = full / "run"
        line = _one_line_error(limode(["run", "--preset", "smoke", "--out", str(out)]))
        assert f"{out / '.lock'}: No space left on device" in line, line
        assert not out.exists() and sorted(p.name for p in full.iterdir()) == ["filler"]


def test_a_failing_lock_write_removes_the_lock(tmp_path, monkeypatch, capsys):
    """The same through the real CLI without a mount: os.write of the lock fails with ENOSPC."""
    from limode.cli import main

    write = os.write

    def full_for_the_lock(fd, data):
        if os.readlink(f"/proc/self/fd/{fd}").endswith("/.lock"):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # as the kernel's: no file named
        return write(fd, data)

    monkeypatch.setattr(os, "write", full_for_the_lock)
    for existed in (False, True):  # a new --out, and an empty one the user made
        out = tmp_path / f"run-{existed}"
        if existed:
            out.mkdir()
        assert main(["run", "--preset", "smoke", "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"limode run: error: {out / '.lock'}: No space left on device: free some space and run it "
                       f"again"], err
        assert not (out / ".lock").exists()
        assert out.exists() == existed and (not existed or not any(out.iterdir()))  # as it was before
