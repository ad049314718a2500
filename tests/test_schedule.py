"""`limode run`'s job schedule (engine/run.py `_Jobs`) on a real executor: a job goes to a free
process only once its backbone is there, the first-asked (longest) of the ready ones first."""
import concurrent.futures as cf
import threading

import pytest

from limode.config import get_preset
from limode.engine.run import _Jobs


def _jobs(n: int):
    cfg = get_preset("smoke")
    cfg.jobs = n
    jobs = _Jobs(cfg, None, None, {}, {})
    jobs.pool = cf.ThreadPoolExecutor(n)  # a real executor in place of the process pool
    return jobs


def test_a_ready_job_is_not_held_behind_one_whose_backbone_is_still_training():
    jobs, started, gate, running = _jobs(1), [], threading.Event(), threading.Event()

    def job(name, ckpt=None):
        started.append((name, ckpt))
        if name == "pretrain dymoes":
            running.set()
            gate.wait(10)
        return f"ckpt-{name.split()[-1]}"

    try:
        dymoes = jobs._ask(job, lambda _: ("pretrain dymoes",))
        limode = jobs._ask(job, lambda p: ("limode", p), dymoes)  # asked first: the longest job
        er = jobs._ask(job, lambda p: ("er", p), "ckpt-dense")  # its backbone is already there
        assert running.wait(10) and started == [("pretrain dymoes", None)]  # one process: the rest wait for it
        gate.set()
        jobs.wait()
        # the process freed by the pre-training takes LiMoDE (first asked, now ready), then ER
        assert started[1:] == [("limode", "ckpt-dymoes"), ("er", "ckpt-dense")]
        assert (limode.result(), er.result()) == ("ckpt-limode", "ckpt-er")
    finally:
        jobs.pool.shutdown()


def test_jobs_of_a_failed_backbone_fail_with_it_and_the_failure_is_raised():
    jobs = _jobs(2)

    def boom():
        raise RuntimeError("pre-training diverged")

    try:
        pre = jobs._ask(boom, lambda _: ())
        after = jobs._ask(lambda p: p, lambda p: (p,), pre)
        with pytest.raises(RuntimeError, match="diverged"):
            jobs.wait()
        jobs._dispatch()
        assert isinstance(after.exception(), RuntimeError)
    finally:
        jobs.pool.shutdown()
