"""`limode bench`: parameters, FLOPs, latency and training-step time, side by side in one run.

Models (all on the same policy config): the dense backbone, TAIL (task LoRA, 10 tasks learned,
one active), LiMoDE after stage 1 (DyMoES), and LiMoDE in stage 2 with 1, 5 and 10 lifelong
experts. Every ratio is against TAIL measured in the same process.
"""
from __future__ import annotations

import dataclasses
import statistics
import time

import torch

from limode.config import DyMoESConfig, PolicyConfig, RunConfig, get_preset
from limode.learners import get_learner
from limode.policy.language import MINILM_DIM
from limode.policy.model import Policy

BENCH_PRESETS = {"small": "quick"}  # bench preset -> the run preset whose policy it measures


def _policy(pcfg: PolicyConfig, shapes, moe: bool) -> Policy:
    return Policy(dataclasses.replace(pcfg, moe=DyMoESConfig() if moe else None), shapes, 4, MINILM_DIM)


def _adapted(learner_name: str, cfg: RunConfig, pol: Policy, n_tasks: int):
    """The policy as that learner adapts it after `n_tasks` tasks: the learners' own placement."""
    learner = get_learner(learner_name)(pol, cfg)
    for k in range(n_tasks):
        learner.start_task(k)
    with torch.no_grad():  # finished experts are non-zero after training; so make them here
        for b in learner.banks:
            b.B_old.normal_(0, 0.02)
    return learner.policy_for_task(n_tasks - 1), learner.banks


def build_models(cfg: RunConfig, shapes) -> dict[str, tuple[Policy, list]]:
    pcfg = cfg.policy
    models = {"dense": (_policy(pcfg, shapes, False), []),
              "tail": _adapted("tail", cfg, _policy(pcfg, shapes, False), 10),
              "limode_stage1": (_policy(pcfg, shapes, True), [])}
    for n in (1, 5, 10):
        models[f"limode_stage2_{n}"] = _adapted("limode", cfg, _policy(pcfg, shapes, True), n)
    return models


def _batch(shapes, B: int, T: int):
    obs = {k: torch.randn(B, T, *s) for k, s in shapes.items()}
    return {"obs": obs, "lang": torch.randn(B, MINILM_DIM), "actions": torch.rand(B, T, 4) * 2 - 1,
            "valid": torch.ones(B, T, dtype=torch.bool)}


def _median_time(fn, repeats: int, warmup: int) -> float:
    for _ in range(warmup):
        fn()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def measure(pol: Policy, shapes, T: int, repeats: int, warmup: int) -> dict:
    from torch.utils.flop_counter import FlopCounterMode

    one = _batch(shapes, 1, T)
    pol.eval()
    with FlopCounterMode(display=False) as fc:
        pol.select_action(one["obs"], one["lang"])
    latency = _median_time(lambda: pol.select_action(one["obs"], one["lang"]), repeats, warmup)
    pol.train()
    batch = _batch(shapes, 32, T)
    params = [p for p in pol.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)

    def step():
        loss, _ = pol(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    train = _median_time(step, max(3, repeats // 5), 2)
    return {"trainable_params": sum(p.numel() for p in params), "total_params": sum(p.numel() for p in pol.parameters()),
            "flops_per_step": int(fc.get_total_flops()), "latency_ms": 1e3 * latency, "train_step_ms": 1e3 * train}


def run_bench(preset: str = "small", repeats: int = 50, warmup: int = 5, cfg: RunConfig | None = None) -> dict:
    if cfg is None:
        if preset not in BENCH_PRESETS:
            raise ValueError(f"unknown bench preset {preset!r}; available: {', '.join(BENCH_PRESETS)}")
        cfg = get_preset(BENCH_PRESETS[preset])
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(cfg.benchmark)
    shapes = bench.obs_shapes(cfg.policy.obs_mode, cfg.policy.image_size)
    T = cfg.policy.history
    models = build_models(cfg, shapes)
    rows = {name: measure(pol, shapes, T, repeats, warmup) for name, (pol, _) in models.items()}
    # coefficient replay memory of one task: replay_tokens router inputs per layer, fp16
    pol, lb = models["limode_stage2_10"]
    for b in lb:
        b.remember(torch.randn(cfg.experts.replay_tokens, b.base.in_features))
    replay = sum(b.memory_bytes()[0] for b in lb)
    tail = rows["tail"]
    ratios = {name: {"inference_latency": r["latency_ms"] / tail["latency_ms"],
                     "train_step": r["train_step_ms"] / tail["train_step_ms"],
                     "flops": r["flops_per_step"] / tail["flops_per_step"]} for name, r in rows.items()}
    return {"preset": preset, "device": "cpu", "threads": torch.get_num_threads(), "history": T,
            "models": rows, "ratios": ratios,
            "ratios_vs_tail": {k: ratios["limode_stage2_10"][k] for k in ("inference_latency", "train_step")},
            "replay_mb_per_task": replay / 2**20}


def format_bench(res: dict) -> str:
    lines = [f"{'model':<18} {'trainable':>10} {'total':>10} {'MFLOPs':>8} {'latency ms':>11} {'train ms':>9} "
             f"{'lat/TAIL':>9} {'train/TAIL':>10}"]
    for name, r in res["models"].items():
        q = res["ratios"][name]
        lines.append(f"{name:<18} {r['trainable_params']:>10,} {r['total_params']:>10,} {r['flops_per_step'] / 1e6:>8.1f} "
                     f"{r['latency_ms']:>11.2f} {r['train_step_ms']:>9.1f} {q['inference_latency']:>9.2f} {q['train_step']:>10.2f}")
    lines.append(f"replay memory (LiMoDE coefficients): {res['replay_mb_per_task']:.2f} MB per task")
    return "\n".join(lines)
