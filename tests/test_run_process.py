"""`limode run` as a process: a live run directory locked against a second process, SIGTERM
handled as Ctrl-C with no worker left behind, bad output paths and seed lists refused in one line."""
from __future__ import annotations

import os
import subprocess
import sys
import time

from procs import ARGS, alive, descendants

from limode.cli import main



def _start(args):
    return subprocess.Popen([sys.executable, "-W", "ignore", "-m", "limode", *args], stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)


def test_a_live_run_directory_is_locked_against_a_second_process(tmp_path):
    """Two real processes started at once on one new directory: exactly one runs, the other is
    refused; while the winner lives, neither a new run nor --resume may use its directory."""
    out = tmp_path / "run"
    args = ["run", "--preset", "smoke", "--jobs", "1", "--workers", "1"]  # one process each: the lock is the parent's
    procs = [_start(args + ["--out", str(out)]) for _ in range(2)]
    try:
        t0 = time.time()
        while all(p.poll() is None for p in procs):
            assert time.time() - t0 < 120, "neither process was refused"
            time.sleep(0.05)
        loser = next(p for p in procs if p.poll() is not None)
        winner = next(p for p in procs if p is not loser)
        err = loser.stderr.read()
        assert loser.returncode == 2 and "Traceback" not in err, err
        assert "in use by a running limode process" in err or "already holds" in err, err
        assert winner.poll() is None
        while not (out / "run.json").exists():
            time.sleep(0.05)
        for again in (["run", "--resume", str(out)], args + ["--out", str(out)]):
            r = subprocess.run([sys.executable, "-W", "ignore", "-m", "limode", *again], capture_output=True,
                               text=True, timeout=120)
            assert r.returncode == 2 and f"(pid {winner.pid})" in r.stderr, r.stderr[-2000:]
        assert winner.poll() is None  # untouched by the refused ones
    finally:
        for p in procs:
            p.kill()
            p.wait()
            p.stderr.close()


def test_sigterm_stops_a_run_as_ctrl_c_does(tmp_path):
    """SIGTERM to `limode run` (a scheduler, `kill`): the same message and resume command as Ctrl-C,
    exit 143, and no worker left behind."""
    out = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "limode.cli", *ARGS, "--out", str(out)], start_new_session=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while not ((out / "log.jsonl").exists() and '"epoch"' in (out / "log.jsonl").read_text()):
        assert proc.poll() is None and time.time() - t0 < 300
        time.sleep(0.05)
    workers = descendants(proc.pid)
    assert workers
    import signal

    os.killpg(proc.pid, signal.SIGTERM)  # to the whole process group, as a scheduler sends it: workers included
    err = proc.communicate(timeout=60)[1].decode()
    assert proc.returncode == 143, err[-2000:]
    assert f"terminated (SIGTERM); continue with `limode run --resume {out}`" in err and "Traceback" not in err
    t0 = time.time()
    while any(alive(w) for w in workers):
        assert time.time() - t0 < 30, "a worker outlived the terminated run"
        time.sleep(0.1)


def test_an_unwritable_long_out_path_is_one_line(tmp_path, capsys):
    long = tmp_path / ("x" * 300)
    assert main(["run", "--preset", "smoke", "--out", str(long)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err and "name too long" in err.lower()


def test_a_seed_list_with_a_hole_is_refused(capsys):
    assert main(["run", "--preset", "smoke", "--seeds", "0,,1"]) == 2
    assert "--seeds: expected comma-separated integers" in capsys.readouterr().err


def test_the_fork_server_loads_no_renderer_and_survives_a_sigterm():
    """limode's pools on Linux: the fork server that forks the workers holds torch but no MuJoCo,
    EGL or GL library (their backend is chosen from the environment when they load), and a SIGTERM
    to it (a process group's, as a scheduler sends) leaves it serving: the run handles that signal,
    and the server's death would SIGKILL every worker first."""
    import signal
    from multiprocessing import forkserver
    from pathlib import Path

    from limode.utils import spawn_pool

    pool = spawn_pool(1)
    try:
        assert pool.submit(os.getpid).result() != os.getpid()
    finally:
        pool.shutdown()
    server = forkserver._forkserver._forkserver_pid
    maps = Path(f"/proc/{server}/maps").read_text()
    assert "libtorch" in maps
    assert not [lib for lib in ("mujoco", "libEGL", "libGL", "libOSMesa") if lib in maps]
    os.kill(server, signal.SIGTERM)
    time.sleep(0.5)
    assert alive(server)
    pool = spawn_pool(1)
    try:
        assert pool.submit(os.getpid).result() != os.getpid()
    finally:
        pool.shutdown()
