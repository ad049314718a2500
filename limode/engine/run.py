"""`limode run` / `limode lifelong` as jobs: the (seed, backbone) pre-trainings and the (seed,
method) lifelong jobs, one scheduler (in this process, or a pool of processes), resume and the
reuse of finished work, the run directory's files (`limode.rundir`) and results.json.

`run(cfg, out)` is `limode run`: for every seed it pre-trains the backbones the methods need
(dense for the baselines, DyMoES for LiMoDE), runs LIBERO's lifelong protocol per method and
writes `results.json` (atomically) plus a success-matrix heatmap per method.
"""
from __future__ import annotations

import dataclasses
import random
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from limode import rundir
from limode.benchmarks import get_benchmark
from limode.checkpoint import load_checkpoint, save_checkpoint
from limode.config import RunConfig
from limode.engine.demos import check_demo_inputs, episode_caps, heldout_demos, prepare_demos
from limode.engine.lifelong import learn_sequence, new_rows
from limode.engine.pretrain import pretrain, reusable_pretrain
from limode.engine.progress import BARS, log
from limode.eval.metrics import lifelong_metrics
from limode.eval.report import aggregate
from limode.eval.evaluator import Evaluator
from limode.learners import get_learner, make_learner
from limode.learners.base import replay_bytes
from limode.policy.language import lang_dim, task_embeddings
from limode.utils import (NonFiniteLoss, generator_from, generator_state, legacy_numpy_from, legacy_numpy_state,
                          provenance, python_random_from, python_random_state, resolve_device, route_mujoco_log,
                          seed_everything, spawn_pool, stop_pool, to_device, write_json_atomic)


def lifelong(cfg: RunConfig, bench, method: str, seed: int, pretrained: Path, demos: dict, evaluator: Evaluator,
             out_dir: Path | None = None) -> dict:
    """One (method, seed) job: LIBERO's lifelong protocol (`limode.engine.lifelong`) from the
    backbone `pretrained`; returns its result record.

    With `out_dir` (a run directory) the job's state is saved there after every task and its
    record when it ends; called again on the same directory it continues after the last saved
    task (or returns the finished record), with the results an uninterrupted job gives."""
    tasks = list(demos)
    fp = rundir.job_fingerprint(cfg.to_dict(), method, seed, tasks, pretrained)
    if out_dir is not None and (done := rundir.read_record(out_dir, method, seed, fp)) is not None:
        return done
    t0 = time.time()
    lang = task_embeddings(bench, tasks, cfg.policy.language)
    demo_list = [demos[t] for t in tasks]
    tc = cfg.lifelong
    K = len(tasks)
    caps = episode_caps(cfg, demo_list)
    spath = rundir.state_path(out_dir, method, seed) if out_dir is not None else None
    p = cfg.policy
    device = resolve_device(cfg.device)

    def new_learner():
        policy, _ = load_checkpoint(pretrained, expect=checkpoint_expect(cfg, bench))
        # a stage-2 setting: this run's, whatever the backbone's checkpoint recorded (the lifelong
        # checkpoint then carries it, so a rebuild places adapters as this run did)
        policy.cfg = dataclasses.replace(policy.cfg, frozen_vision=p.frozen_vision)
        policy.freeze_vision()
        if device.type != "cpu":  # before the learner attaches its own modules and tensors, on the policy's device
            policy.to(device)
        return make_learner(method, policy, cfg)

    found = rundir.find_state(out_dir, method, seed) if out_dir is not None else None
    st = rundir.load_state(found) if found is not None else None
    if st is not None:
        rundir.check_fingerprint(found, st.get("fingerprint"), fp)
    seed_everything(seed)
    learner = new_learner()  # resumed: made as the job made it, then given its saved state
    if st is not None:  # the job as it stood after its last saved task
        try:
            learner.load_state_dict(to_device(st["learner"], device))  # saved as CPU tensors
        except (KeyError, ValueError, RuntimeError) as e:
            raise ValueError(f"{found}: the saved learner state does not fit {method} ({type(e).__name__}: {e}); "
                             f"delete it to redo that job from its first task") from None
        rng, rows, spent = generator_from(st["rng"]), st["rows"], st["spent"]
        torch.set_rng_state(st["torch_rng"])
        if "cuda_rng" in st:  # a GPU job's: its expert inits and dropout draw from the CUDA generator
            torch.cuda.set_rng_state(st["cuda_rng"])
        np.random.set_state(legacy_numpy_from(st["numpy_rng"]))
        random.setstate(python_random_from(st["python_rng"]))
        log(f"[{method} seed {seed}] resumed after task {st['next_task']}/{K} from {found}")
        rundir.log_event(out_dir, "job_resumed", method=method, seed=seed, next_task=st["next_task"] + 1)
    else:
        rng = np.random.default_rng(seed)
        rows = new_rows(K)
        spent = {"train_s": 0.0, "eval_s": 0.0, "wall_s": 0.0}
    held = heldout_demos(cfg, bench, tasks)

    def evaluate(j: int) -> float:
        t = time.time()
        sr = evaluator.evaluate(learner.policy_for_task(j), tasks[j], lang[j], caps[j])
        spent["eval_s"] += time.time() - t
        return sr

    def check(j: int, episodes: int) -> float:
        """The learner's own rollouts (layouts neither demonstrated nor evaluated), timed apart."""
        t = time.time()
        sr = evaluator.evaluate(learner.policy_for_task(j), tasks[j], lang[j], caps[j], layouts="check",
                                episodes=episodes)
        spent["check_s"] = spent.get("check_s", 0.0) + time.time() - t
        return sr

    learner.check = check

    bar = None

    def on_epoch(k: int, event: dict) -> None:
        nonlocal bar
        if bar is None:
            bar = tqdm(total=tc.epochs, desc=f"{method} seed {seed}, task {k + 1}/{K} ({tasks[k]})", unit="ep", **BARS)
        rundir.log_event(out_dir, "epoch", method=method, seed=seed, task=k + 1, **event)
        bar.update(1)
        bar.set_postfix(loss=f"{event['loss']:.3f}", **({"sr": f"{event['success']:.2f}"} if "success" in event else {}))
        if event["epoch"] == tc.epochs:
            bar.close()
            bar = None

    try:
        for k in learn_sequence(learner, tasks, demo_list, lang, cfg.policy.history, tc, rng, evaluate, rows, spent,
                                held, on_epoch):
            curve, best, S = rows["curves"][k], rows["selected"][k], rows["S"]
            fit = rows["fit"][k] if held else None
            log(f"[{method} seed {seed}] after task {k + 1}/{K} ({tasks[k]}): curve {np.round(curve, 2).tolist()}, "
                f"selected {best:.2f}, row {np.round(S[k][:k + 1], 2).tolist()}"
                + (f", BC NLL train {fit['train_nll_selected']:.3f} held-out {fit['heldout_nll_selected']:.3f}"
                   if fit else ""))
            if spath is not None:  # everything the next task depends on, RNG states included
                spent_now = dict(spent, wall_s=spent["wall_s"] + time.time() - t0)
                rundir.save_state(spath, {"fingerprint": fp, "tasks": tasks, "next_task": k + 1,
                                          "learner": learner.state_dict(), "rng": generator_state(rng),
                                          "rows": rows, "spent": spent_now, "torch_rng": torch.get_rng_state(),
                                          "numpy_rng": legacy_numpy_state(np.random.get_state()),
                                          "python_rng": python_random_state(random.getstate()),
                                          **({"cuda_rng": torch.cuda.get_rng_state()} if device.type == "cuda" else {})})
                rundir.log_event(out_dir, "task", method=method, seed=seed, task=k + 1, name=tasks[k], curve=curve,
                                 selected=best, row=S[k][:k + 1], wall_s=round(spent_now["wall_s"], 1))
    except NonFiniteLoss as e:
        raise NonFiniteLoss(f"{method} seed {seed}, {e}") from None
    finally:
        if bar is not None:
            bar.close()
    S, curves = rows["S"], rows["curves"]
    if out_dir is not None:
        save_checkpoint(learner.policy, out_dir / method / f"seed{seed}", learner.adapter_spec(),
                        benchmark=bench.name, tasks=tasks, stage="lifelong", method=method)
    record = {
        "tasks": tasks,
        "success_matrix": S,
        "curves": curves,
        "selected": rows["selected"],
        "selected_epoch": rows["selected_epoch"],
        "eval_epochs": tc.eval_epochs(),
        "router_drift": rows["drift"] if any(d is not None for d in rows["drift"]) else None,
        **({"probes": rows["probes"]} if rows.get("probes") else {}),
        **({"fit": rows["fit"]} if rows.get("fit") else {}),
        "metrics": lifelong_metrics(S, curves),
        "trainable_params": learner.trainable_params(),
        "total_params": learner.total_params(),
        "replay_bytes_per_task": replay_bytes(learner),
        "wall_s": round(spent["wall_s"] + time.time() - t0, 1),  # over every part of a resumed job
        "train_s": round(spent["train_s"], 1),  # optimisation steps
        "eval_s": round(spent["eval_s"], 1),  # rollouts (curves and rows)
        **({"check_s": round(spent["check_s"], 1)} if "check_s" in spent else {}),  # the learner's own rollouts
    }
    if out_dir is not None:
        rundir.write_record(out_dir, method, seed, record, fp)
        rundir.log_event(out_dir, "job_done", method=method, seed=seed, metrics=record["metrics"],
                         wall_s=record["wall_s"])
    return record


def checkpoint_expect(cfg: RunConfig, bench) -> dict:
    """What a pre-trained checkpoint must have been made for to start this run's stage 2 (a
    checkpoint made for other observations, actions or instruction embeddings is refused)."""
    p = cfg.policy
    return {"obs_shapes": bench.obs_shapes(p.obs_mode, p.image_size), "action_dim": bench.action_dim,
            "lang_dim": lang_dim(p.language, bench)}


def backbone_of(method: str, cfg: RunConfig) -> str:
    """LiMoDE needs its DyMoES backbone; the baselines use `cfg.baseline_backbone`."""
    return "dymoes" if get_learner(method).backbone == "dymoes" else cfg.baseline_backbone


def _job_init():
    import warnings

    BARS["disable"] = True  # parallel jobs log one line per task instead of interleaved progress bars
    warnings.filterwarnings("ignore")
    torch.set_num_threads(1)


def _pretrain_job(cfg_dict: dict, backbone: str, seed: int, out: str, tasks: list[str]) -> str:
    cfg = RunConfig.from_dict(cfg_dict)
    bench = get_benchmark(cfg.benchmark)
    base = prepare_demos(cfg, bench, tasks)  # the base tasks the parent found demos for: a read
    return str(pretrain(cfg, bench, backbone, seed, base, Path(out)))


def _lifelong_job(cfg_dict: dict, method: str, seed: int, ckpt: str, out: str) -> dict:
    cfg = RunConfig.from_dict(cfg_dict)
    bench = get_benchmark(cfg.benchmark)
    life = prepare_demos(cfg, bench, cfg.lifelong_tasks, lifelong=True)
    cfg.eval.workers = 1  # in-process rollouts: the job is itself one of the parallel processes
    evaluator = Evaluator.from_config(bench, cfg)
    try:
        return lifelong(cfg, bench, method, seed, Path(ckpt), life, evaluator, Path(out))
    finally:
        evaluator.close()


class _Inline:
    """A job of this process as a future: it runs when its result is first asked for, so an
    in-process run goes seed by seed in the methods' order, as the results are collected."""

    def __init__(self, fn, *args):
        self.fn, self.args, self.done, self.value = fn, args, False, None

    def result(self):
        if not self.done:
            self.value, self.done = self.fn(*(a.result() if isinstance(a, _Inline) else a for a in self.args)), True
        return self.value


class _Jobs:
    """The schedule of `run`'s jobs: with cfg.jobs > 1 a pool of that many processes (one torch
    thread and in-process rollouts each), else this process with the run's evaluator (its
    rollout workers, each job when its result is first needed); `pretrain` / `lifelong` return
    futures either way, `lifelong` taking its checkpoint as a future too. In a pool, a job is
    handed to a process only when one is free, the first-asked of the jobs whose backbone is
    ready (the longest first, as `run` asks), so a backbone finished early starts its jobs at
    once and a queue never holds a short job in front of a long one; `wait()` runs the pool."""

    def __init__(self, cfg: RunConfig, bench, out: Path, base: dict, life: dict):
        self.cfg, self.bench, self.out, self.base, self.life = cfg, bench, out, base, life
        self.pool = self.evaluator = None
        self.waiting: list = []  # (job's future, its checkpoint: None, a path or a future, fn, args(path)), asked order
        self.running: dict = {}  # pool future -> the job's future

    def __enter__(self):
        if self.cfg.jobs > 1:
            self.pool = spawn_pool(self.cfg.jobs, _job_init)
        else:
            self.evaluator = Evaluator.from_config(self.bench, self.cfg)
        return self

    def __exit__(self, kind, err, tb):
        if self.evaluator is not None:
            self.evaluator.close()
        if self.pool is not None:
            if kind is None:
                self.pool.shutdown()
            else:  # a failed job or Ctrl-C: drop the queued jobs and stop the running ones
                stop_pool(self.pool)

    def _ask(self, fn, args, ckpt=None):
        import concurrent.futures as cf

        fut = cf.Future()
        self.waiting.append((fut, ckpt, fn, args))
        self._dispatch()
        return fut

    def _dispatch(self) -> None:
        """Fill the free processes with the first-asked jobs whose checkpoint is there."""
        for item in list(self.waiting):
            if len(self.running) >= self.cfg.jobs:
                return
            fut, ckpt, fn, args = item
            pending = hasattr(ckpt, "done")  # a backbone's pre-training (else a path, or none)
            if pending and not ckpt.done():
                continue
            self.waiting.remove(item)
            if pending and ckpt.exception() is not None:  # its backbone failed: so does the job
                fut.set_exception(ckpt.exception())
                continue
            self.running[self.pool.submit(fn, *args(ckpt.result() if pending else ckpt))] = fut

    def wait(self) -> None:
        """A pool: run it until every job asked for has finished (raises the first failure)."""
        import concurrent.futures as cf

        while self.running:
            done, _ = cf.wait(list(self.running), return_when=cf.FIRST_COMPLETED)
            for f in done:
                job = self.running.pop(f)
                if f.exception() is not None:
                    job.set_exception(f.exception())
                    raise f.exception()
                job.set_result(f.result())
            self._dispatch()
        if self.waiting:
            raise RuntimeError(f"{len(self.waiting)} job(s) left waiting on a backbone that never finished")

    def pretrain(self, backbone: str, seed: int):
        if self.pool is not None:
            return self._ask(_pretrain_job, lambda _: (self.cfg.to_dict(), backbone, seed, str(self.out), list(self.base)))
        return _Inline(lambda: str(pretrain(self.cfg, self.bench, backbone, seed, self.base, self.out)))

    def lifelong(self, method: str, seed: int, ckpt):
        """`ckpt`: the backbone's path, or the future of its pre-training."""
        if self.pool is not None:
            return self._ask(_lifelong_job, lambda path: (self.cfg.to_dict(), method, seed, path, str(self.out)), ckpt)
        return _Inline(lambda c: lifelong(self.cfg, self.bench, method, seed, Path(c), self.life, self.evaluator,
                                          self.out), ckpt)


def run(cfg: RunConfig, out: Path, pretrained: Path | None = None, resume: bool = False) -> dict:
    """The whole experiment. With cfg.jobs > 1 the (seed, backbone) pre-trainings and the
    (seed, method) lifelong runs are independent jobs on a pool of that many processes, each with
    one torch thread and in-process evaluation (a policy of this size is per-op-overhead bound, so
    processes scale where threads do not); the results equal those of a cfg.jobs = 1 run with
    cfg.threads = 1 and cfg.eval.workers = 1, whatever the number of jobs. `pretrained`: a run
    directory whose pretrain/<backbone>-seed<s> checkpoints of the same settings are used instead
    of pre-training again. `out` is laid out first (limode.rundir); resume=True continues the run
    stopped there (finished pre-trainings, tasks and jobs are not redone) with the results an
    uninterrupted run gives."""
    out = Path(out)
    resolve_device(cfg.device)  # no GPU for device=cuda: the error before anything is laid out
    bench = get_benchmark(cfg.benchmark)
    for m in cfg.methods:
        get_learner(m)  # fail fast on an unknown method name
    options = {"pretrained": str(Path(pretrained).resolve()) if pretrained is not None else None}
    check_demo_inputs(cfg, bench, cfg.base_tasks, cfg.lifelong_tasks)  # before anything is laid out
    if pretrained is not None:  # before anything is laid out or recorded
        needed = sorted({(backbone_of(m, cfg), s) for s in cfg.seeds for m in cfg.methods})
        rundir.check_pretrained(pretrained, needed)
        for b, s in needed:  # their settings too (the base tasks with demos are checked once known)
            reusable_pretrain(cfg, bench, b, s, None, pretrained)
    if resume:
        rundir.check_resumed(out, "run", cfg.to_dict())
    else:
        rundir.start_run(out, "run", cfg.to_dict(), options)
    try:  # the run directory's lock is held from here (start_run / check_resumed) to the end
        route_mujoco_log(out / "mujoco.log")
        torch.set_num_threads(cfg.threads)
        t0 = time.time()
        base = prepare_demos(cfg, bench, cfg.base_tasks, strict=False)
        # only a task the scripted expert cannot solve is left out (any other failure is an error)
        left_out = [t for t in cfg.base_tasks if t not in base]
        if left_out:
            rundir.log_event(out, "base_tasks_left_out", tasks=left_out,
                             reason="no demonstrations: the scripted expert solved none, or the dataset has none")
        life = prepare_demos(cfg, bench, cfg.lifelong_tasks, lifelong=True)
        per_method: dict[str, list] = {m: [] for m in cfg.methods}
        backbones = sorted({backbone_of(m, cfg) for m in cfg.methods})
        reused = {}
        for root in ([pretrained] if pretrained is not None else []) + ([out] if resume else []):
            for s in cfg.seeds:
                for b in backbones:
                    ck = None if (s, b) in reused else reusable_pretrain(cfg, bench, b, s, list(base), root)
                    if ck is not None:
                        reused[(s, b)] = ck
                        log(f"pre-trained {b} seed {s}: reusing {ck}")
        def finished(s: int, m: str) -> dict | None:
            """The job's record if it finished with this run's settings and backbone (a record copied
            from another run, or one whose backbone is gone, is refused, not merged)."""
            if not rundir.record_path(out, m, s).exists():
                return None
            ck = reused.get((s, backbone_of(m, cfg)))
            if ck is None:
                raise ValueError(f"{rundir.record_path(out, m, s)}: its pre-trained backbone "
                                 f"({backbone_of(m, cfg)}, seed {s}) is not in {out / 'pretrain'}"
                                 + (f" nor {pretrained}" if pretrained is not None else "")
                                 + ", so the record cannot be checked; delete it to redo that job")
            return rundir.read_record(out, m, s, rundir.job_fingerprint(cfg.to_dict(), m, s, list(life), ck))

        done = {(s, m): rec for s in cfg.seeds for m in cfg.methods if (rec := finished(s, m)) is not None}
        if done:
            log(f"resumed: {len(done)} of {len(cfg.seeds) * len(cfg.methods)} (seed, method) jobs already finished")
        with _Jobs(cfg, bench, out, base, life) as jobs:
            pre = {(s, b): jobs.pretrain(b, s) for s in cfg.seeds for b in backbones if (s, b) not in reused
                   and any((s, m) not in done and backbone_of(m, cfg) == b for m in cfg.methods)}
            futs = {}
            for s in cfg.seeds:  # per seed, the longest jobs first: a pool runs them in this order
                for m in sorted(cfg.methods, key=lambda m: -get_learner(m).cost):
                    if (s, m) not in done:
                        key = (s, backbone_of(m, cfg))
                        futs[(s, m)] = jobs.lifelong(m, s, str(reused[key]) if key in reused else pre[key])
            jobs.wait()
            for s in cfg.seeds:
                for m in cfg.methods:
                    per_method[m].append(done[(s, m)] if (s, m) in done else futs[(s, m)].result())
        results = {
            "benchmark": cfg.benchmark,
            "preset": cfg.name,
            "seeds": list(cfg.seeds),
            "methods": {m: aggregate(r, cfg.seeds) for m, r in per_method.items()},
            "base_tasks_used": list(base),
            "base_tasks_left_out": left_out,
            # a resumed run: the time of its earlier sessions too (up to their last logged event)
            "wall_s": round(time.time() - t0 + (rundir.earlier_wall_s(out) if resume else 0.0), 1),
            "config": cfg.to_dict(),
            "provenance": provenance(),
        }
        if resume:
            results["resumed"] = True
        from limode.eval.plots import success_heatmap

        for m, rec in results["methods"].items():
            success_heatmap(rec["success_matrix"], rec["tasks"], f"{m} ({cfg.name})", out / f"heatmap_{m}.png")
        write_json_atomic(out / "results.json", results)
        rundir.log_event(out, "done", wall_s=results["wall_s"])
    finally:
        rundir.unlock(out)
    return results


def run_lifelong(cfg: RunConfig, out: Path, method: str | None = None, seed: int = 0, checkpoint: Path | None = None,
                 resume: bool = False) -> dict:
    """`limode lifelong`: one method and seed over the lifelong sequence from a pre-trained
    checkpoint, in its own run directory `out` (resume=True continues the run stopped there, with
    the method, seed and checkpoint it started with); writes and returns results.json."""
    out = Path(out)
    resolve_device(cfg.device)  # no GPU for device=cuda: the error before anything is laid out
    if resume:
        _, opts = rundir.read_run(out, "lifelong")
        rundir.check_resumed(out, "lifelong", cfg.to_dict())
    else:
        if checkpoint is None:
            raise ValueError("--checkpoint is required (a pre-trained checkpoint directory from `limode pretrain`)")
        get_learner(method)  # an unknown method fails before the directory is laid out
        from limode.checkpoint import check_spec, read_spec

        # a wrong path, benchmark, task or a checkpoint made for other observations fail before
        # the directory is laid out
        bench = get_benchmark(cfg.benchmark)
        check_spec(Path(checkpoint), read_spec(Path(checkpoint)), checkpoint_expect(cfg, bench))
        check_demo_inputs(cfg, bench, lifelong_tasks=cfg.lifelong_tasks)
        opts = {"method": method, "seed": seed, "checkpoint": str(Path(checkpoint).resolve())}
        rundir.start_run(out, "lifelong", cfg.to_dict(), opts)
    method, seed = opts["method"], opts["seed"]
    try:  # the run directory's lock is held from here (start_run / check_resumed) to the end
        route_mujoco_log(out / "mujoco.log")
        torch.set_num_threads(cfg.threads)
        bench = get_benchmark(cfg.benchmark)
        demos = prepare_demos(cfg, bench, cfg.lifelong_tasks, lifelong=True)
        ev = Evaluator.from_config(bench, cfg)
        try:
            rec = lifelong(cfg, bench, method, seed, Path(opts["checkpoint"]), demos, ev, out)
        finally:
            ev.close()
        results = {"benchmark": cfg.benchmark, "preset": cfg.name, "seeds": [seed],
                   "methods": {method: aggregate([rec], [seed])}, "config": cfg.to_dict(), "provenance": provenance()}
        write_json_atomic(out / "results.json", results)
        rundir.log_event(out, "done")
    finally:
        rundir.unlock(out)
    return results
