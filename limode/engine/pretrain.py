"""Stage 1: multi-task pre-training of the backbones (dense, DyMoES) on the base tasks."""
from __future__ import annotations

import dataclasses
import json
import os
import time
from pathlib import Path

import numpy as np
import torch
from tqdm.auto import tqdm

from limode import distributed as dist
from limode import rundir
from limode.benchmarks import get_benchmark
from limode.checkpoint import save_checkpoint
from limode.config import RunConfig
from limode.data import WindowDataset
from limode.engine.demos import check_demo_inputs, prepare_demos
from limode.engine.progress import BARS, log
from limode.policy.language import lang_dim, task_embeddings
from limode.policy.model import Policy
from limode.utils import NonFiniteLoss, optimizer_step, read_json, resolve_device, seed_everything, to_device


def make_policy(cfg: RunConfig, bench, backbone: str) -> Policy:
    pcfg = cfg.backbone_policy(backbone)
    return Policy(pcfg, bench.obs_shapes(pcfg.obs_mode, pcfg.image_size), bench.action_dim,
                  lang_dim(pcfg.language, bench))


def pretrain(cfg: RunConfig, bench, backbone: str, seed: int, demos: dict, out_dir: Path) -> Path:
    """Multi-task pre-training on the base tasks with L_BC + lambda * sum L_RDR; returns the checkpoint
    dir. backbone="scratch": no training, the seeded initial weights with the base tasks' input
    normalisation (the baselines trained from scratch on the lifelong sequence)."""
    device = resolve_device(cfg.device)
    seed_everything(seed)
    policy = make_policy(cfg, bench, backbone)
    tasks = list(demos)
    lang = task_embeddings(bench, tasks, cfg.policy.language)
    data = WindowDataset([demos[t] for t in tasks], lang, cfg.policy.history, list(policy.obs_shapes))
    policy.set_normalizer({k: (torch.as_tensor(m), torch.as_tensor(s)) for k, (m, s) in data.normalizer().items()})
    if device.type != "cpu":  # initialised and normalised on the CPU as ever: the same initial weights
        policy.to(device)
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
               **{**BARS, "disable": BARS.get("disable", False) or not lead})
    steps, t_start = 0, time.time()
    for epoch in range(tc.epochs):
        nll_sum, n = 0.0, 0
        for batch in data.epoch(tc.batch_size, rng, tc.max_steps_per_epoch, dist.rank(), dist.world()):
            batch = to_device(batch, device)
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


def run_pretrain(cfg: RunConfig, backbone: str, seed: int, out: Path, progress=print) -> Path:
    """`limode pretrain`: the backbone pre-trained on cfg.base_tasks into out/pretrain/; returns
    the checkpoint. A checkpoint of the same settings already there is returned as it is, one of
    other settings is refused, and so is a run's directory (its backbones are its own). Under
    torchrun every rank joins (limode.distributed): rank 0 records missing demos first, the others
    then read them; rank 0 alone reports and holds the checkpoint's lock."""
    torch.set_num_threads(cfg.threads)
    resolve_device(cfg.device)  # no GPU for device=cuda: the error before any work
    bench = get_benchmark(cfg.benchmark)
    out = Path(out)
    if (out / rundir.RUN_FILE).exists():  # a run's directory: its backbones are its own
        raise ValueError(f"--out {out} holds a `limode {read_json(out / rundir.RUN_FILE).get('command')}` "
                         f"run ({out / rundir.RUN_FILE}), whose pre-trained backbones are that run's; pre-train "
                         f"into another --out")
    # an existing checkpoint of other settings is refused (the first setting that differs), one of these reused
    try:
        found = reusable_pretrain(cfg, bench, backbone, seed, list(cfg.base_tasks), out)  # demos for all: strict
    except ValueError as e:
        raise ValueError(f"{str(e).split('; not reused')[0]}: a checkpoint of other settings is not replaced; "
                         f"pre-train into another --out, or delete it") from None
    if found is not None:
        progress(f"pre-trained {backbone} backbone of these settings already in {found}: reused, not trained again")
        return found
    check_demo_inputs(cfg, bench, cfg.base_tasks)  # bad input refused before anything is created
    # one writer per checkpoint (other backbones and seeds may pre-train into the same --out at
    # once); taken before torchrun's ranks meet, by rank 0 alone (its ranks share the checkpoint)
    guard = out / "pretrain" / f".{backbone}-seed{seed}.lock"
    made = [d for d in (out, out / "pretrain") if not d.exists()]  # removed again if left empty
    locked = os.environ.get("RANK", "0") == "0"
    created = rundir.lock(guard) if locked else False
    dist.init()
    try:
        with dist.rank_zero_first():
            demos = prepare_demos(cfg, bench, cfg.base_tasks)
        ckpt = pretrain(cfg, bench, backbone, seed, demos, out)
        if dist.rank() == 0:
            ranks = f" on {dist.world()} ranks" if dist.active() else ""
            progress(f"pre-trained {backbone} backbone on {len(demos)} tasks{ranks}: {ckpt}")
        return ckpt
    finally:
        if locked:
            rundir.unlock(guard, remove=created)
            for d in ([guard] if created else []) + made[::-1]:
                if d.is_dir() and not any(d.iterdir()):
                    d.rmdir()
        dist.shutdown()
