import contextlib
import fcntl
import io
import os

# idle OpenMP threads sleep instead of spinning, here and in every process a test starts (they
# inherit the environment; read when torch loads): with torch's 2 threads per process and more
# processes than cores (rollout workers, parallel jobs, pytest-xdist's workers) spinning threads
# take the cores the working ones wait for; a run's threads and results are unchanged
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
import torch  # noqa: E402

torch.set_num_threads(1)  # two pytest-xdist workers on two cores: a second thread per worker only waits

# pytest-xdist (.ci/run: `-n 2 --dist loadgroup --no-loadscope-reorder`, which keeps the order below): each file is one unit of work, run by one worker
# (its module fixtures built once), except the files of a group below, which share a session fixture
# and so go to one worker together; the longest units are handed out first
GROUPS = {"test_checkpoint_cli.py": "smoke_run", "test_ablations.py": "smoke_run", "test_analyze.py": "smoke_run",
          "test_rollout_check.py": "smoke_run"}
LONGEST_FIRST = ("test_resume.py", "smoke_run", "test_sweep.py", "test_bench.py", "test_frozen_vision.py",
                 "test_run_process.py", "test_libero.py", "test_report.py", "test_distributed.py",
                 "test_float_fingerprint.py", "test_serve.py", "test_learners.py", "test_benchmarks.py")


def pytest_collection_modifyitems(config, items):
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        return
    for item in items:
        item.add_marker(pytest.mark.xdist_group(GROUPS.get(item.path.name, item.path.name)))
    rank = {g: i for i, g in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda it: rank.get(GROUPS.get(it.path.name, it.path.name), len(rank)))  # stable


@pytest.fixture(scope="session", autouse=True)
def _isolated_cache(tmp_path_factory):
    """Demos and embeddings of the test session go to a fresh cache, never the user's. Under
    pytest-xdist the workers share one (limode writes its files atomically), and the smoke preset's
    demos, which most end-to-end tests train on, are recorded there once, by whichever worker
    comes first, while the other waits."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["LIMODE_CACHE"] = str(tmp_path_factory.mktemp("limode_cache"))
        yield
        return
    cache = tmp_path_factory.getbasetemp().parent / "limode_cache"
    cache.mkdir(exist_ok=True)
    os.environ["LIMODE_CACHE"] = str(cache)
    with open(cache / ".tests.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            _record_smoke_demos()
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)
    yield


def _record_smoke_demos():
    """What `limode run --preset smoke` records before it trains (nothing when already there)."""
    from limode.benchmarks import get_benchmark
    from limode.config import get_preset
    from limode.engine.demos import prepare_demos

    cfg = get_preset("smoke")
    bench = get_benchmark(cfg.benchmark)
    with contextlib.redirect_stderr(io.StringIO()):  # the progress bar
        prepare_demos(cfg, bench, cfg.base_tasks, strict=False)
        prepare_demos(cfg, bench, cfg.lifelong_tasks, lifelong=True)


@pytest.fixture(scope="session")
def smoke_run(tmp_path_factory):
    """`limode run --preset smoke` (every method, the preset's settings), made once per session and
    shared: (its run directory, what it printed). Read it; a test that writes into a run copies it
    first."""
    from limode.cli import main

    out = tmp_path_factory.mktemp("smoke_run") / "smoke"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        assert main(["run", "--preset", "smoke", "--out", str(out)]) == 0
    return out, printed.getvalue()
