"""The stages, each its own function: demos -> pre-training -> lifelong loop -> results.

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

from limode.benchmarks import get_benchmark
from limode.checkpoint import load_checkpoint, save_checkpoint
from limode.config import RunConfig
from limode.data import WindowDataset
from limode.recording import demo_path, ensure_demos, load_task_demos, resolve_noise
from limode.eval.metrics import lifelong_metrics
from limode.eval.report import aggregate
from limode.eval.rollout import Evaluator
from limode.learners import get_learner, make_learner
from limode.policy.language import lang_dim, task_embeddings
from limode.policy.model import Policy
from limode import distributed as dist
from limode import rundir
from limode.utils import (NonFiniteLoss, optimizer_step, provenance, route_mujoco_log, seed_everything, stop_pool,
                          spawn_pool, write_json_atomic)


_BARS = {"disable": None}  # progress bars: on a terminal only (tqdm's None); parallel jobs turn them off


def log(msg: str) -> None:
    tqdm.write(msg)


# ------------------------------------------------------------------------------ data
def prepare_demos(cfg: RunConfig, bench, tasks, strict: bool = True, lifelong: bool = False) -> dict:
    """Demos for `tasks` (generated when absent). strict=False (pre-training) leaves out, and
    names, the tasks the scripted expert cannot solve: the paper pre-trains on the LIBERO-90
    tasks that have demonstrations. `lifelong`: the tasks are learned one by one, so their files
    also get `data.heldout_demos` more demos (`heldout_demos` reads them; training never does)."""
    for t in tasks:
        bench.check_task(t)
    p = cfg.policy
    from limode.data.lerobot import is_lerobot

    if is_lerobot(cfg.data.data_dir):
        return _lerobot_demos(cfg, bench, tasks, strict)
    bar = tqdm(total=len(tasks), desc="demos", unit="task", **_BARS)

    def done(info):
        bar.update(1)
        bar.set_postfix_str(f"{info['task']} {info['kept']}/{info['attempts']}")
        if "error" in info:
            log(f"no demonstrations for {info['task']}, left out: {info['error']}")

    n = cfg.data.demos_per_task + (cfg.data.heldout_demos if lifelong else 0)
    paths = ensure_demos(bench.name, tasks, n, cfg.data.data_dir, p.obs_mode, p.image_size,
                         cfg.data.extra_steps, cfg.eval.workers, progress=done, strict=strict,
                         action_noise=cfg.data.action_noise)
    bar.update(len(tasks) - bar.n)
    bar.close()
    return load_task_demos(bench, paths, p.obs_mode, p.image_size, cfg.data.demos_per_task)


def heldout_demos(cfg: RunConfig, bench, tasks) -> dict:
    """The `data.heldout_demos` demos of each lifelong task after its training demos, from the
    files `prepare_demos(..., lifelong=True)` made (empty without held-out demos)."""
    h, n = cfg.data.heldout_demos, cfg.data.demos_per_task
    if not h:
        return {}
    from limode.data.lerobot import is_lerobot

    if is_lerobot(cfg.data.data_dir):
        raise ValueError("data.heldout_demos: held-out demos are recorded ones; a LeRobot --data-dir has none")
    p = cfg.policy
    paths = {t: demo_path(cfg.data.data_dir, bench, t, p.obs_mode, p.image_size,
                          resolve_noise(bench, cfg.data.action_noise)) for t in tasks}
    out = load_task_demos(bench, paths, p.obs_mode, p.image_size, n + h)
    for t, d in out.items():
        if len(d.episodes) < n + h:
            raise ValueError(f"{paths[t]}: {len(d.episodes)} demos, fewer than demos_per_task + heldout_demos = {n + h}")
        d.episodes = d.episodes[n:]
    return out


@torch.no_grad()
def bc_nll(policy, data: WindowDataset, chunk: int = 256) -> float:
    """The behaviour-cloning NLL per valid timestep over every window of `data` (eval mode)."""
    was = policy.training
    policy.eval()
    total = count = 0.0
    try:
        for s in range(0, len(data), chunk):
            batch = data.batch(np.arange(s, min(s + chunk, len(data))))
            valid = float(batch["valid"].float().sum())
            total += float(policy(batch)[0]) * valid
            count += valid
    finally:
        policy.train(was)
    return total / max(count, 1.0)


def _lerobot_demos(cfg: RunConfig, bench, tasks, strict: bool) -> dict:
    """--data-dir is a LeRobotDataset: its episodes of `tasks` (at most data.demos_per_task each);
    nothing is recorded into a user's dataset."""
    from limode.data.lerobot import read_lerobot

    root = cfg.data.data_dir
    have = read_lerobot(root, bench, cfg.policy.obs_mode, cfg.policy.image_size, tasks, cfg.data.demos_per_task)
    missing = [t for t in tasks if t not in have]
    if missing and strict:
        raise ValueError(f"{root}: the LeRobot dataset has no episodes of {missing} (it has {sorted(have)})")
    for t in missing:
        log(f"no demonstrations for {t} in the LeRobot dataset {root}, left out")
    out = {}
    for t in tasks:
        if t in have:
            d = have[t]
            if len(d.episodes) < cfg.data.demos_per_task:
                log(f"{root}: {t} has {len(d.episodes)} episodes (data.demos_per_task is {cfg.data.demos_per_task})")
            d.episodes = d.episodes[:cfg.data.demos_per_task]
            out[t] = d
    return out


def make_policy(cfg: RunConfig, bench, backbone: str) -> Policy:
    pcfg = cfg.backbone_policy(backbone)
    return Policy(pcfg, bench.obs_shapes(pcfg.obs_mode, pcfg.image_size), bench.action_dim,
                  lang_dim(pcfg.language, bench))


# ------------------------------------------------------------------------------ stage 1
def pretrain(cfg: RunConfig, bench, backbone: str, seed: int, demos: dict, out_dir: Path) -> Path:
    """Multi-task pre-training on the base tasks with L_BC + lambda * sum L_RDR; returns the checkpoint
    dir. backbone="scratch": no training, the seeded initial weights with the base tasks' input
    normalisation (the baselines trained from scratch on the lifelong sequence)."""
    seed_everything(seed)
    policy = make_policy(cfg, bench, backbone)
    tasks = list(demos)
    lang = task_embeddings(bench, tasks, cfg.policy.language)
    data = WindowDataset([demos[t] for t in tasks], lang, cfg.policy.history, list(policy.obs_shapes))
    policy.set_normalizer({k: (torch.as_tensor(m), torch.as_tensor(s)) for k, (m, s) in data.normalizer().items()})
    tc = cfg.pretrain if backbone != "scratch" else dataclasses.replace(cfg.pretrain, epochs=0)
    opt = torch.optim.AdamW(policy.parameters(), lr=tc.lr, weight_decay=tc.weight_decay, fused=True)
    steps_per_epoch = min(len(data) // tc.batch_size or 1, tc.max_steps_per_epoch or 1 << 30)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, tc.epochs * steps_per_epoch))
    rng = np.random.default_rng(seed)  # the same on every data-parallel rank: the same global batches
    rdr_w = cfg.dymoes.rdr_weight if backbone == "dymoes" else 0.0
    policy.train()
    lead = dist.rank() == 0
    model = policy
    if dist.active():  # torchrun: gradients averaged over ranks (limode.distributed)
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(policy)
    bar = tqdm(total=tc.epochs * steps_per_epoch, desc=f"pretrain {backbone} seed{seed}", unit="step",
               **{**_BARS, "disable": _BARS.get("disable", False) or not lead})
    steps, t_start = 0, time.time()
    for epoch in range(tc.epochs):
        nll_sum, n = 0.0, 0
        for batch in data.epoch(tc.batch_size, rng, tc.max_steps_per_epoch, dist.rank(), dist.world()):
            if dist.active():
                total = dist.all_sum(batch["valid"].sum().float()).clamp(min=1.0)  # valid steps of the global batch
                nll, info = model(batch, valid_total=total / dist.world())
                info["nll"] = float(dist.all_sum(nll.detach())) / dist.world()  # the global batch's NLL
                if not np.isfinite(info["nll"]):  # every rank sees the global value: all stop together
                    raise NonFiniteLoss(f"pretrain {backbone} seed {seed}, step {steps + 1} (epoch {epoch + 1}): "
                                        f"loss is {info['nll']} on the global batch; no checkpoint written")
            else:
                nll, info = model(batch)
            loss = nll + rdr_w * policy.rdr_loss() if rdr_w else nll
            try:
                optimizer_step(opt, loss, tc.grad_clip)
            except NonFiniteLoss as e:
                raise NonFiniteLoss(f"pretrain {backbone} seed {seed}, step {steps + 1} (epoch {epoch + 1}): {e}; "
                                    f"no checkpoint written") from None
            sched.step()
            steps += 1
            nll_sum, n = nll_sum + info["nll"], n + 1
            bar.update(1)
            bar.set_postfix(nll=f"{info['nll']:.3f}", epoch=epoch + 1)
        if lead:
            rundir.log_event(out_dir, "pretrain_epoch", backbone=backbone, seed=seed, epoch=epoch + 1, steps=steps,
                             nll=nll_sum / max(1, n), wall_s=round(time.time() - t_start, 2),
                             **({"ranks": dist.world()} if dist.active() else {}))
    bar.close()
    ckpt = out_dir / "pretrain" / f"{backbone}-seed{seed}"
    if lead:
        log(f"[pretrain {backbone} seed {seed}] {steps} steps in {time.time() - t_start:.0f} s, "
            f"last nll {info['nll']:.3f}" if steps else f"[pretrain {backbone} seed {seed}] no steps")
        save_checkpoint(policy, ckpt, benchmark=bench.name, tasks=tasks, stage="pretrain", backbone=backbone,
                        **pretrain_settings(cfg, seed))
        rundir.log_event(out_dir, "pretrain_done", backbone=backbone, seed=seed, steps=steps,
                         wall_s=round(time.time() - t_start, 2), checkpoint=str(ckpt))
    dist.barrier()  # the other ranks return once the checkpoint is written
    return ckpt


def pretrain_settings(cfg: RunConfig, seed: int) -> dict:
    """What a pre-trained checkpoint depends on besides its policy config and tasks."""
    from limode.recording import resolve_noise

    return {"seed": seed, "pretrain": dataclasses.asdict(cfg.pretrain), "demos_per_task": cfg.data.demos_per_task,
            "action_noise": resolve_noise(get_benchmark(cfg.benchmark), cfg.data.action_noise),
            "extra_steps": cfg.data.extra_steps, "rdr_weight": cfg.dymoes.rdr_weight}


# policy settings that only the lifelong stage reads: a backbone is reusable whatever they were
STAGE2_POLICY_FIELDS = ("frozen_vision",)


def reusable_pretrain(cfg: RunConfig, bench, backbone: str, seed: int, tasks: list[str] | None,
                      root: Path) -> Path | None:
    """root/pretrain/<backbone>-seed<seed> if it holds a checkpoint of these settings, None if absent;
    a checkpoint of other settings is refused, naming the first setting that differs. tasks: the
    base tasks with demonstrations (None: any subset of cfg.base_tasks)."""
    import json

    from limode.checkpoint import read_spec

    ckpt = Path(root) / "pretrain" / f"{backbone}-seed{seed}"
    if not rundir.is_checkpoint(ckpt):
        return None
    spec = read_spec(ckpt)
    pcfg = cfg.backbone_policy(backbone)
    if tasks is None:
        tasks = [t for t in cfg.base_tasks if t in set(spec.get("tasks") or ())]
    want = {"policy": dataclasses.asdict(pcfg), "benchmark": bench.name, "tasks": list(tasks), "backbone": backbone,
            **pretrain_settings(cfg, seed)}
    want = json.loads(json.dumps(want))  # tuples as lists, as in the file
    spec = {**spec, "policy": {k: v for k, v in (spec.get("policy") or {}).items() if k not in STAGE2_POLICY_FIELDS}}
    want["policy"] = {k: v for k, v in want["policy"].items() if k not in STAGE2_POLICY_FIELDS}
    for key, value in want.items():
        if key not in spec:
            raise ValueError(f"{ckpt / 'config.json'} records no {key!r}, so it cannot be checked against this "
                             f"run; not reused (pre-train again: drop --pretrained)")
        if spec[key] != value:
            raise ValueError(f"{ckpt / 'config.json'}: {key} is {spec[key]!r}, this run has {value!r}; "
                             f"not reused (pass another --pretrained, or none to pre-train)")
    return ckpt


# ------------------------------------------------------------------------------ stage 2
def episode_caps(cfg: RunConfig, demo_list) -> list[int | None]:
    """Per-task step caps: `max_steps_factor` x mean demo length, or the evaluator's own cap."""
    f = cfg.eval.max_steps_factor
    if not f:
        return [None] * len(demo_list)
    return [int(np.ceil(f * np.mean([len(e) for e in d.episodes]))) for d in demo_list]


def lifelong(cfg: RunConfig, bench, method: str, seed: int, pretrained: Path, demos: dict, evaluator: Evaluator,
             out_dir: Path | None = None) -> dict:
    """LIBERO's lifelong protocol for one method and seed; returns its result record.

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
    if spath is not None and spath.exists():
        st = rundir.load_state(spath)
        rundir.check_fingerprint(spath, st.get("fingerprint"), fp)
        learner, rng, rows = st["learner"], st["rng"], st["rows"]
        torch.set_rng_state(st["torch_rng"])
        np.random.set_state(st["numpy_rng"])
        random.setstate(st["python_rng"])
        spent = st["spent"]
        log(f"[{method} seed {seed}] resumed after task {st['next_task']}/{K} from {spath}")
        rundir.log_event(out_dir, "job_resumed", method=method, seed=seed, next_task=st["next_task"] + 1)
    else:
        seed_everything(seed)
        p = cfg.policy
        policy, _ = load_checkpoint(pretrained, expect={  # refuse a checkpoint made for other observations
            "obs_shapes": bench.obs_shapes(p.obs_mode, p.image_size), "action_dim": bench.action_dim,
            "lang_dim": lang_dim(p.language, bench)})
        # a stage-2 setting: this run's, whatever the backbone's checkpoint recorded (the lifelong
        # checkpoint then carries it, so a rebuild places adapters as this run did)
        policy.cfg = dataclasses.replace(policy.cfg, frozen_vision=p.frozen_vision)
        policy.freeze_vision()
        learner = make_learner(method, policy, cfg)
        rng = np.random.default_rng(seed)
        rows = {"S": [[None] * K for _ in range(K)], "curves": [], "selected": [], "selected_epoch": [], "drift": []}
        spent = {"train_s": 0.0, "eval_s": 0.0, "wall_s": 0.0}
    S, curves, selected, drift = rows["S"], rows["curves"], rows["selected"], rows["drift"]
    held = heldout_demos(cfg, bench, tasks)
    selected_epoch = rows.setdefault("selected_epoch", [])
    keys = list(learner.policy.obs_shapes)
    start = len(curves)  # tasks finished before this call

    def evaluate(j: int) -> float:
        t = time.time()
        sr = evaluator.evaluate(learner.policy_for_task(j), tasks[j], lang[j], caps[j])
        spent["eval_s"] += time.time() - t
        return sr

    for k in range(start, K):
        task = tasks[k]
        data = training_windows(learner, k, demo_list, lang, cfg.policy.history, keys)
        tag = {"method": method, "seed": seed, "task": k + 1}
        fit: dict = {}

        def measure_fit(when: str, k=k, data=data, fit=fit):
            """The task's BC NLL on its training windows and held-out demos (data.heldout_demos)."""
            pol = learner.policy_for_task(k)
            fit[f"train_nll_{when}"] = bc_nll(pol, data)
            test = WindowDataset([held[tasks[k]]], lang[k:k + 1], cfg.policy.history, keys)
            fit[f"heldout_nll_{when}"] = bc_nll(pol, with_features(learner, test))

        curve, (at, best), unchanged = learn_task(learner, k, data, tc, rng, evaluate, spent, tag, out_dir,
                                            desc=f"{method} seed {seed}, task {k + 1}/{K} ({task})",
                                            measure=measure_fit if held else None)
        if held:
            rows.setdefault("fit", []).append(fit)
        S[k][:k + 1] = evaluate_row(k, best, unchanged, evaluate)
        curves.append(curve)
        selected.append(best)  # the restored checkpoint's success, before end_task
        selected_epoch.append(at)  # its index in the curve (0: before training)
        drift.append(learner.router_drift())
        probe = learner.probe(k, evaluate, lambda j: training_windows(learner, j, demo_list, lang, cfg.policy.history, keys))
        if probe is not None:
            rows.setdefault("probes", []).append(probe)
        log(f"[{method} seed {seed}] after task {k + 1}/{K} ({task}): curve {np.round(curve, 2).tolist()}, "
            f"selected {best:.2f}, row {np.round(S[k][:k + 1], 2).tolist()}"
            + (f", BC NLL train {fit['train_nll_selected']:.3f} held-out {fit['heldout_nll_selected']:.3f}" if held else ""))
        if spath is not None:  # everything the next task depends on, RNG states included
            spent_now = dict(spent, wall_s=spent["wall_s"] + time.time() - t0)
            rundir.save_state(spath, {"fingerprint": fp, "tasks": tasks, "next_task": k + 1, "learner": learner, "rng": rng,
                                      "rows": rows, "spent": spent_now, "torch_rng": torch.get_rng_state(),
                                      "numpy_rng": np.random.get_state(), "python_rng": random.getstate()})
            rundir.log_event(out_dir, "task", method=method, seed=seed, task=k + 1, name=task, curve=curve,
                             selected=best, row=S[k][:k + 1], wall_s=round(spent_now["wall_s"], 1))
    if out_dir is not None:
        save_checkpoint(learner.policy, out_dir / method / f"seed{seed}", learner.adapter_spec(),
                        benchmark=bench.name, tasks=tasks, stage="lifelong", method=method)
    record = {
        "tasks": tasks,
        "success_matrix": S,
        "curves": curves,
        "selected": selected,
        "selected_epoch": selected_epoch,
        "eval_epochs": tc.eval_epochs(),
        "router_drift": drift if any(d is not None for d in drift) else None,
        **({"probes": rows["probes"]} if rows.get("probes") else {}),
        **({"fit": rows["fit"]} if rows.get("fit") else {}),
        "metrics": lifelong_metrics(S, curves),
        "trainable_params": learner.trainable_params(),
        "total_params": learner.total_params(),
        "replay_bytes_per_task": learner.replay_bytes_per_task(),
        "wall_s": round(spent["wall_s"] + time.time() - t0, 1),  # over every part of a resumed job
        "train_s": round(spent["train_s"], 1),  # optimisation steps
        "eval_s": round(spent["eval_s"], 1),  # rollouts (curves and rows)
    }
    if out_dir is not None:
        rundir.write_record(out_dir, method, seed, record, fp)
        rundir.log_event(out_dir, "job_done", method=method, seed=seed, metrics=record["metrics"],
                         wall_s=record["wall_s"])
    return record


def training_windows(learner, k: int, demo_list, lang, history: int, keys) -> WindowDataset:
    """The windows task k trains on (the learner's choice); with `policy.frozen_vision` their
    frames replaced by the frozen tower's features, computed once per frame."""
    return with_features(learner, learner.training_data(k, demo_list, lang, history, keys))


def with_features(learner, data: WindowDataset) -> WindowDataset:
    """`data` with its frames replaced by the frozen tower's features (`policy.frozen_vision`)."""
    for key in learner.policy.feature_shapes():
        data.obs[key] = learner.policy.frame_features(key, data.obs[key], data.lang[torch.from_numpy(data.task)])
    return data


def learn_task(learner, k: int, data, tc, rng, evaluate, spent: dict, tag: dict, out_dir: Path | None = None,
               desc: str = "", measure=None) -> tuple[list[float], tuple[int, float], bool]:
    """Train `learner` on task k for tc.epochs, evaluating after epochs 0, eval_every, ... and the
    last; the best checkpoint is restored (LIBERO's rule: replaced only on a strict improvement,
    so on ties the earliest), then end_task runs. Returns the success curve, (the restored
    checkpoint's index in the curve, its success) and whether end_task left its weights as they
    were. Training time (start_task, the epochs, end_task) is added to spent["train_s"].
    `measure(when)`, if given, runs on the restored checkpoint ("selected") and after end_task
    ("after"); it changes no weights and draws no random numbers."""
    t = time.time()
    learner.start_task(k, data)  # LiMoDE: a forward over the task's windows for its new query
    spent["train_s"] += time.time() - t
    evals = tc.eval_epochs()
    curve = [evaluate(k)]  # epoch 0
    best, at, snap = curve[0], 0, learner.snapshot()
    bar = tqdm(range(1, tc.epochs + 1), desc=desc, unit="ep", **_BARS)
    for epoch in bar:
        learner.start_epoch(epoch)
        t = time.time()
        losses = []
        for batch in data.epoch(tc.batch_size, rng, tc.max_steps_per_epoch):
            try:
                info = learner.observe(batch)
            except NonFiniteLoss as e:
                raise NonFiniteLoss(f"{desc}, epoch {epoch}: {e}; no results written") from None
            losses.append(info["loss"])
        spent["train_s"] += time.time() - t
        event = {**tag, "epoch": epoch, "loss": float(np.mean(losses))}
        if epoch in evals:
            sr = evaluate(k)
            curve.append(sr)
            event["success"] = sr
            if sr > best:  # LIBERO's `prev_success_rate < success_rate`: ties keep the earliest
                best, at, snap = sr, len(curve) - 1, learner.snapshot()
        rundir.log_event(out_dir, "epoch", **event)
        bar.set_postfix(loss=f"{info['loss']:.3f}", sr=f"{curve[-1]:.2f}")
    bar.close()
    learner.restore(snap)
    if measure is not None:
        measure("selected")
    t = time.time()
    learner.end_task(k, data)  # memories; LiMoDE's after-task replay, PackNet's pruning and fine-tuning
    spent["train_s"] += time.time() - t
    if measure is not None:
        measure("after")
    return curve, (at, best), learner.same_as(snap)


def evaluate_row(k: int, best: float, unchanged: bool, evaluate) -> list[float]:
    """Row k of the success matrix: every task so far on the policy after task k. Rollouts are
    deterministic, so when end_task left the restored weights as they were, task k's entry is the
    success just measured on them; the other entries (and a changed task k) are rolled out."""
    return [best if (j == k and unchanged) else evaluate(j) for j in range(k + 1)]


# ------------------------------------------------------------------------------ everything
def backbone_of(method: str, cfg: RunConfig) -> str:
    """LiMoDE needs its DyMoES backbone; the baselines use `cfg.baseline_backbone`."""
    return "dymoes" if get_learner(method).backbone == "dymoes" else cfg.baseline_backbone


def _job_init():
    import warnings

    _BARS["disable"] = True  # parallel jobs log one line per task instead of interleaved progress bars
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
    futures either way, `lifelong` taking its checkpoint as a future too."""

    def __init__(self, cfg: RunConfig, bench, out: Path, base: dict, life: dict):
        self.cfg, self.bench, self.out, self.base, self.life = cfg, bench, out, base, life
        self.pool = self.evaluator = None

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

    def pretrain(self, backbone: str, seed: int):
        if self.pool is not None:
            return self.pool.submit(_pretrain_job, self.cfg.to_dict(), backbone, seed, str(self.out), list(self.base))
        return _Inline(lambda: str(pretrain(self.cfg, self.bench, backbone, seed, self.base, self.out)))

    def lifelong(self, method: str, seed: int, ckpt):
        """`ckpt`: the backbone's path, or the future of its pre-training."""
        if self.pool is not None:
            ckpt = ckpt.result() if hasattr(ckpt, "result") else ckpt
            return self.pool.submit(_lifelong_job, self.cfg.to_dict(), method, seed, ckpt, str(self.out))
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
    bench = get_benchmark(cfg.benchmark)
    for m in cfg.methods:
        get_learner(m)  # fail fast on an unknown method name
    options = {"pretrained": str(Path(pretrained).resolve()) if pretrained is not None else None}
    if pretrained is not None:  # before anything is laid out or recorded
        rundir.check_pretrained(pretrained, [(backbone_of(m, cfg), s) for s in cfg.seeds for m in cfg.methods])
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
    if resume:
        _, opts = rundir.read_run(out, "lifelong")
        rundir.check_resumed(out, "lifelong", cfg.to_dict())
    else:
        if checkpoint is None:
            raise ValueError("--checkpoint is required (a pre-trained checkpoint directory from `limode pretrain`)")
        get_learner(method)  # an unknown method fails before the directory is laid out
        from limode.checkpoint import read_spec

        read_spec(Path(checkpoint))  # a wrong path fails before the directory is laid out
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


def run_pretrain(cfg: RunConfig, backbone: str, seed: int, out: Path, progress=print) -> Path:
    """`limode pretrain`: the backbone pre-trained on cfg.base_tasks into out/pretrain/; returns
    the checkpoint. Under torchrun every rank joins (limode.distributed): rank 0 records missing
    demos first, the others then read them; rank 0 alone reports."""
    torch.set_num_threads(cfg.threads)
    bench = get_benchmark(cfg.benchmark)
    dist.init()
    try:
        with dist.rank_zero_first():
            demos = prepare_demos(cfg, bench, cfg.base_tasks)
        ckpt = pretrain(cfg, bench, backbone, seed, demos, Path(out))
        if dist.rank() == 0:
            ranks = f" on {dist.world()} ranks" if dist.active() else ""
            progress(f"pre-trained {backbone} backbone on {len(demos)} tasks{ranks}: {ckpt}")
        return ckpt
    finally:
        dist.shutdown()
