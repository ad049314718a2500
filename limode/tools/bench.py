"""`limode bench`: parameters, FLOPs, latency, training step and memory, side by side in one run.

Models (all on the same policy config): the dense backbone, TAIL (task LoRA, 10 tasks learned,
one active), LiMoDE after stage 1 (DyMoES), and LiMoDE in stage 2 with 1, 5, 10, 30 and 100 lifelong
experts. Every ratio is against TAIL measured in the same process.

A control step is what a rollout runs: the encoders on the one new frame (earlier frames' tokens
are cached) plus the temporal transformer and head over the full window. `latency_ms` and
`flops_per_step` measure that; `latency_full_window_ms` re-encodes all T frames (no cache).

Presets:
    small  the policy `limode run`'s quick preset trains (state observations, Meta-World sizes)
    paper  the paper's sizes: CLIP ViT-B/32 on the static camera (LIBERO 128x128, resized to 224),
           a 6-layer 256-wide temporal transformer, LIBERO's 7-D actions. Real CLIP weights when
           `$LIMODE_CLIP` (or the local Hugging Face cache) has them, else a randomly initialised
           ViT-B/32: same costs, and the output says which.
"""
from __future__ import annotations

import dataclasses
import os
import statistics
import time
from contextlib import nullcontext

import numpy as np
import torch

from limode.config import PolicyConfig, RunConfig, get_preset
from limode.learners import make_learner
from limode.learners.limode import replay_picks
from limode.policy.language import MINILM_DIM
from limode.policy.model import Policy
from limode.policy.rollout import RolloutPolicy
from limode.utils import provenance

BENCH_PRESETS = ("small", "paper")
SCALING = (10, 30, 100)  # default lifelong expert counts of the cost-versus-tasks rows ("scaling")
EVAL_WORKERS = (1, 2, 4)  # default rollout-worker counts of the evaluation row
REPLAY_WINDOWS = 1000  # the task size whose replay memory `limode bench` reports when it has no cap
SPREAD_WARN = 0.15  # a ratio whose rounds differ by more than this (relative) is flagged as noisy
CLIP_ID = "openai/clip-vit-base-patch32"


@dataclasses.dataclass
class BenchSetup:
    cfg: RunConfig
    shapes: dict
    action_dim: int
    clip: str | None = None  # the CLIP weights used (paper preset)
    clip_pretrained: bool | None = None


def resolve_clip() -> tuple[str, bool]:
    """Real CLIP weights if this machine has them, else the random stand-in of the same size."""
    from limode.policy.clip import load_clip_vision

    for source in filter(None, (os.environ.get("LIMODE_CLIP"), CLIP_ID)):
        try:
            load_clip_vision(source)
            return source, True
        except FileNotFoundError:
            continue
    return "random-B/32", False


def setup(preset: str, clip: str | None = None) -> BenchSetup:
    if preset == "small":
        cfg = get_preset("quick")
        from limode.benchmarks import get_benchmark

        bench = get_benchmark(cfg.benchmark)
        return BenchSetup(cfg, bench.obs_shapes(cfg.policy.obs_mode, cfg.policy.image_size), bench.action_dim)
    if preset == "paper":
        if clip is None:
            clip, pretrained = resolve_clip()
        else:
            from limode.policy.clip import load_clip_vision

            pretrained = load_clip_vision(clip)[1]
        cfg = RunConfig(
            name="bench-paper",
            policy=PolicyConfig(obs_mode="image", vision="clip", clip=clip, embed_dim=256, n_layers=6, n_heads=8,
                                history=10, dropout=0.0, image_size=128, clip_blocks_adapted=4),
            # 64 router inputs per layer and task: ~5 MB at these widths (256 would be ~20 MB)
            learners={"limode": {"rank": 8, "top_k": 2, "replay_tokens": 64}, "tail": {"rank": 8}})
        shapes = {"proprio": (12,), "agentview_rgb": (128, 128, 3)}  # LIBERO proprio + static camera
        return BenchSetup(cfg, shapes, 7, clip, pretrained)
    raise ValueError(f"unknown bench preset {preset!r}; available: {', '.join(BENCH_PRESETS)}")


def _policy(cfg: RunConfig, shapes, action_dim: int, backbone: str) -> Policy:
    return Policy(cfg.backbone_policy(backbone), shapes, action_dim, MINILM_DIM)


def _adapted(learner_name: str, cfg: RunConfig, pol: Policy, n_tasks: int):
    """The policy as that learner adapts it after `n_tasks` tasks: the learners' own placement."""
    learner = make_learner(learner_name, pol, cfg)
    for k in range(n_tasks):
        learner.start_task(k)
    with torch.no_grad():  # finished experts are non-zero after training; so make them here
        for b in learner.banks:
            b.B_old.normal_(0, 0.02)
    return learner.policy_for_task(n_tasks - 1), learner.banks


def build_models(s: BenchSetup, experts=SCALING) -> dict[str, tuple[Policy, list]]:
    """TAIL, the dense and DyMoES backbones, and LiMoDE in stage 2 with 1, 5, 10 and each of
    `experts` lifelong experts (LiMoDE-10 is the headline row)."""
    cfg = s.cfg
    models = {"dense": (_policy(cfg, s.shapes, s.action_dim, "dense"), []),
              "tail": _adapted("tail", cfg, _policy(cfg, s.shapes, s.action_dim, "dense"), 10),
              "limode_stage1": (_policy(cfg, s.shapes, s.action_dim, "dymoes"), [])}
    for n in sorted({1, 5, 10, *experts}):
        models[f"limode_stage2_{n}"] = _adapted("limode", cfg, _policy(cfg, s.shapes, s.action_dim, "dymoes"), n)
    return models


def _model_mb(pol: Policy) -> float:
    """Weights and buffers (every expert, router and the frozen backbone), MB."""
    return sum(t.numel() * t.element_size() for t in (*pol.parameters(), *pol.buffers())) / 2**20


def _count_grouped_mm() -> None:
    """FLOPs of torch._grouped_mm (LiMoEAM's grouped path), which flop_counter has no formula for."""
    from torch.utils.flop_counter import register_flop_formula

    try:
        @register_flop_formula(torch.ops.aten._grouped_mm)
        def _flops(a_shape, b_shape, *args, out_shape=None, **kwargs) -> int:
            return 2 * a_shape[0] * a_shape[1] * b_shape[-1]  # (M, K) rows against (g, K, N)
    except RuntimeError:  # registered already (a second bench in this process)
        pass


def _obs(shapes, lead: tuple[int, ...], device):
    return {k: (torch.randint(0, 256, (*lead, *v), dtype=torch.uint8) if len(v) == 3 else torch.randn(*lead, *v)).to(device)
            for k, v in shapes.items()}


def _train_batch(s: BenchSetup, n: int, device) -> dict:
    """A random training batch of n windows (obs, lang, actions, valid), as the data loader gives."""
    T = s.cfg.policy.history
    return {"obs": _obs(s.shapes, (n, T), device), "lang": torch.randn(n, MINILM_DIM, device=device),
            "actions": torch.rand(n, T, s.action_dim, device=device) * 2 - 1,
            "valid": torch.ones(n, T, dtype=torch.bool, device=device)}


def _round_ratio(xs: list[float], ys: list[float]) -> float:
    """The median over rounds of each round's xs / ys (times measured in the same rounds)."""
    return statistics.median(a / b for a, b in zip(xs, ys))


def _device_hooks(device: str, amp: bool):
    """(sync, autocast) for timing on `device`: a CUDA sync after each timed call (a no-op on the
    CPU) and bf16 autocast with `amp`."""
    sync = torch.cuda.synchronize if device.startswith("cuda") else (lambda: None)
    autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if amp else nullcontext
    return sync, autocast


def _median_time(fn, repeats: int, warmup: int, sync=lambda: None) -> float:
    for _ in range(warmup):
        fn()
    sync()
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        sync()
        ts.append(time.perf_counter() - t)
    return statistics.median(ts)


def prepare(pol: Policy, s: BenchSetup, device: str, train_batch: int, compile: bool = False,
            amp: bool = False) -> tuple[dict, dict]:
    """Static figures (parameters, FLOPs, the no-cache latency) and the two timed closures of one
    model: a control step and a training step."""
    from torch.utils.flop_counter import FlopCounterMode

    _count_grouped_mm()
    T = s.cfg.policy.history
    pol.to(device)
    sync, autocast = _device_hooks(device, amp)
    lang1 = torch.randn(1, MINILM_DIM, device=device)
    frame = _obs(s.shapes, (1,), device)
    window_obs = _obs(s.shapes, (1, T), device)
    pol.eval()
    rp = RolloutPolicy(pol, lang1)
    rp.observe(frame)  # (1, T, n_tok, C) cached tokens
    if compile:
        rp.compile()

    def control_step():  # one new frame through the encoders, the window through the transformer
        with torch.no_grad(), autocast():
            rp.observe(frame)
            return rp.act()

    with FlopCounterMode(display=False) as fc:
        control_step()
    with FlopCounterMode(display=False) as fc_full:
        pol.select_action(window_obs, lang1)
    with autocast():
        full = _median_time(lambda: pol.select_action(window_obs, lang1), 5, 1, sync)

    batch = _train_batch(s, train_batch, device)
    params = [p for p in pol.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4)

    def train_step():
        with autocast():
            loss, _ = pol(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    static = {"trainable_params": sum(p.numel() for p in params), "total_params": sum(p.numel() for p in pol.parameters()),
              "flops_per_step": int(fc.get_total_flops()), "flops_full_window": int(fc_full.get_total_flops()),
              "latency_full_window_ms": 1e3 * full}
    return static, {"control": control_step, "train": train_step, "sync": sync, "module": pol}


def _spread(xs) -> float:
    """(max - min) / median of a list of positive numbers."""
    return (max(xs) - min(xs)) / statistics.median(xs)


def measure_interleaved(timers: dict[str, dict], repeats: int, warmup: int, rounds: int) -> dict[str, dict]:
    """Latency and training-step time of every model, measured in `rounds` interleaved rounds (each
    round times every model, in a rotated order), so that a change of machine load lands on all
    models alike. Per model: the median over rounds of each round's median, and the spread."""
    names = list(timers)
    lat = {n: [] for n in names}
    train = {n: [] for n in names}
    per_round = max(1, repeats // rounds)
    per_round_train = max(1, repeats // (5 * rounds))
    for r in range(rounds):
        for n in names[r % len(names):] + names[: r % len(names)]:
            t = timers[n]
            if "module" in t:  # mode switches outside the timed calls (eval() also walks every submodule)
                t["module"].eval()
            lat[n].append(_median_time(t["control"], per_round, warmup if r == 0 else 1, t["sync"]))
            if "module" in t:
                t["module"].train()
            train[n].append(_median_time(t["train"], per_round_train, 1, t["sync"]))
    return {n: {"latency_rounds_ms": [1e3 * x for x in lat[n]], "train_rounds_ms": [1e3 * x for x in train[n]]}
            for n in names}


def data_loader_throughput(s: BenchSetup, train_step_s: float, batch_size: int = 32) -> dict:
    """WindowDataset batches per second against what a training step consumes."""
    from limode.data import WindowDataset
    from limode.data.hdf5 import Demos, Episode

    rng = np.random.default_rng(0)
    L, T = 150, s.cfg.policy.history
    def episode():
        obs = {k: v.numpy() for k, v in _obs(s.shapes, (L,), "cpu").items()}
        return Episode(obs, rng.uniform(-1, 1, (L, s.action_dim)).astype(np.float32))

    demos = [Demos(f"t{i}", "x", [episode() for _ in range(10)]) for i in range(5)]
    data = WindowDataset(demos, np.zeros((5, MINILM_DIM), np.float32), T, list(s.shapes))
    n, t0 = 0, time.perf_counter()
    for b in data.epoch(batch_size, rng, max_batches=20):
        n += len(b["actions"])
    rate = n / (time.perf_counter() - t0)
    need = batch_size / train_step_s
    return {"samples_per_s": rate, "consumed_per_s": need, "headroom": rate / need}


def eval_throughput(pol: Policy, workers=EVAL_WORKERS, episodes: int = 8, max_steps: int = 100) -> dict:
    """Meta-World evaluation episodes per second with each of `workers` rollout workers (pool start excluded)."""
    from limode.benchmarks import get_benchmark
    from limode.eval.evaluator import Evaluator

    bench = get_benchmark("metaworld")
    lang = np.zeros(MINILM_DIM, np.float32)
    out = {}
    for w in workers:
        ev = Evaluator(bench, episodes, max_steps, w, "state", 64)
        try:
            ev.evaluate(pol, "reach-v3", lang)  # warm: workers started, envs built
            t0 = time.perf_counter()
            ev.evaluate(pol, "reach-v3", lang)
            out[str(w)] = episodes / (time.perf_counter() - t0)
        finally:
            ev.close()
    return out


def _worker_ready(barrier) -> None:
    """A pool initializer: what a job worker does before its first task (limode's engine imported,
    an optimiser built: torch's first one loads torch._dynamo), then wait until every worker has."""
    import limode.engine.run  # noqa: F401  (the import is the work)

    torch.optim.AdamW([torch.zeros(1, requires_grad=True)])
    barrier.wait(timeout=300)


def pool_start_cost(workers: int = 2, rounds: int = 3) -> dict:
    """Seconds from creating a pool of `workers` processes to all of them having run
    `_worker_ready` (a task's result: each worker's initializer waits for all), with `spawn`ed
    workers (each imports torch and limode itself) and with limode's pool (`limode.utils.spawn_pool`:
    on Linux forked by a fork server that imported them once), in interleaved rounds (medians).
    `first_pool_s`: this process's first limode pool, timed before the rounds (on Linux the fork
    server's own start included, unless an earlier pool of this process started it)."""
    import concurrent.futures as cf
    import multiprocessing as mp

    from limode.utils import pool_context, spawn_pool

    def start(kind: str) -> float:
        t0 = time.perf_counter()
        if kind == "spawn_s":
            ctx = mp.get_context("spawn")
            barrier = ctx.Barrier(workers)
            pool = cf.ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_ready, initargs=(barrier,))
        else:
            barrier = pool_context().Barrier(workers)
            pool = spawn_pool(workers, _worker_ready, (barrier,))
        try:
            # each submit starts a worker (none is idle yet); every initializer waits at the barrier
            # until all have run theirs, so a result means all are ready (which one runs the tasks
            # does not matter)
            for f in [pool.submit(os.getpid) for _ in range(workers)]:
                f.result()
            started = len(pool._processes)
        finally:
            pool.shutdown()
        assert started == workers, f"{started} of {workers} workers started"
        return time.perf_counter() - t0

    first = start("fork_server_s")
    kinds = ("spawn_s", "fork_server_s")
    times: dict[str, list[float]] = {k: [] for k in kinds}
    for r in range(rounds):
        for k in (kinds if r % 2 else kinds[::-1]):
            times[k].append(start(k))
    out = {k: statistics.median(v) for k, v in times.items()}
    return {"workers": workers, **out, "first_pool_s": first, "ratio": out["spawn_s"] / out["fork_server_s"]}


def env_step_cost(task: str = "push-wall-v3", steps: int = 150, rounds: int = 5) -> dict:
    """A Meta-World env step (ms) with Meta-World's own finger-pad contact check (a Python loop
    over contact structs) and with limode's (`limode.benchmarks.metaworld._touching_object`), on
    the same expert actions, in interleaved rounds; their results are equal (tested)."""
    from limode.benchmarks import get_benchmark

    bench = get_benchmark("metaworld")
    ours, plain = bench.make_env(task), bench.make_env(task)
    del plain.env.touching_object  # the class's own method again
    expert, seed, actions = bench.expert(task), bench.eval_seed(task, 0), []
    plain.reset(seed)
    for _ in range(steps):
        actions.append(expert(plain))
        plain.step(actions[-1])
    times: dict[str, list[float]] = {"metaworld_ms": [], "limode_ms": []}
    pairs = [("metaworld_ms", plain), ("limode_ms", ours)]
    for r in range(rounds):
        for key, env in pairs if r % 2 else pairs[::-1]:
            env.reset(seed)
            t0 = time.perf_counter()
            for a in actions:
                env.env.step(a)
            times[key].append((time.perf_counter() - t0) / steps * 1e3)
    ours.close(), plain.close()
    out = {k: statistics.median(v) for k, v in times.items()}
    return {"task": task, **out, "ratio": out["metaworld_ms"] / out["limode_ms"]}


def replay_step_times(models: dict, s: BenchSetup, device: str, train_batch: int, rounds: int,
                      amp: bool = False, experts=SCALING) -> dict[int, dict[str, list[float]]]:
    """Per lifelong-expert count n of `experts`: LiMoDE-n's training step (ms, one per round) without
    L_RS ("plain") and in a replay epoch, L_RS on, with the learner's mini-batch of the n - 1
    earlier tasks' memory (random router inputs): `replay_batch` rows of each ("replay", the
    default) or in all (`replay_split`, "replay_split"); every kind of every n timed in the same
    interleaved rounds. The memory is emptied afterwards."""
    lc = s.cfg.learners["limode"]
    batch = _train_batch(s, train_batch, device)
    sync, autocast = _device_hooks(device, amp)
    steps = {}
    for n in experts:
        pol, banks = models[f"limode_stage2_{n}"]
        pol.to(device).train()
        for b in banks:
            for _ in range(n - 1):
                b.remember(torch.randn(lc.replay_batch, b.base.in_features, device=device))
        opt = torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=1e-4)
        rng = np.random.default_rng(0)

        def step(kind: str, pol=pol, banks=banks, opt=opt, rng=rng):
            with autocast():
                loss = pol(batch)[0]
                if kind != "plain":
                    picks = replay_picks(banks[0].memory_sizes(), lc.replay_batch, kind == "replay_split", rng)
                    rows = banks[0].replay_rows(picks)  # as LiMoDE.replay_loss: once for every layer
                    loss = loss + lc.replay_weight * torch.stack([b.replay_loss(rows) for b in banks]).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        steps[n] = step
    kinds = ("plain", "replay", "replay_split")
    times = {n: {kind: [] for kind in kinds} for n in experts}
    for r in range(rounds + 1):  # round 0 warms up
        for n in experts[r % len(experts):] + experts[:r % len(experts)]:
            for kind in kinds[r % len(kinds):] + kinds[:r % len(kinds)]:
                t = _median_time(lambda: steps[n](kind), 1, 0, sync)
                if r:
                    times[n][kind].append(1e3 * t)
    for n in experts:
        models[f"limode_stage2_{n}"][0].to("cpu")
        for b in models[f"limode_stage2_{n}"][1]:
            b.clear_memory()
    return times


def run_bench(preset: str = "small", repeats: int = 50, warmup: int = 5, cfg: RunConfig | None = None,
              device: str | None = None, train_batch: int | None = None, compile: bool = False,
              throughput: bool | None = None, progress=None, clip: str | None = None, rounds: int = 5,
              eval_episodes: int = 8, experts=SCALING, eval_workers=EVAL_WORKERS) -> dict:
    s = setup(preset, clip) if cfg is None else BenchSetup(cfg, _shapes_of(cfg), 4)
    device = device or ("cuda" if torch.cuda.is_available() else "cpu")
    amp = device.startswith("cuda")  # bf16 autocast on a GPU
    if train_batch is None:  # the paper's batch 32; ViT-B on 2 CPU cores: 2 (stated in the output)
        train_batch = 2 if (preset == "paper" and device == "cpu") else 32
    experts = tuple(sorted(set(experts)))
    models = build_models(s, experts)
    rows, timers = {}, {}
    for name, (pol, _) in models.items():
        if progress:
            progress(name)
        rows[name], timers[name] = prepare(pol, s, device, train_batch, compile, amp)
    rounds = max(1, min(rounds, repeats))
    timed = measure_interleaved(timers, repeats, warmup, rounds)
    for name, t in timed.items():
        rows[name].update(t)
        rows[name]["latency_ms"] = statistics.median(t["latency_rounds_ms"])
        rows[name]["train_step_ms"] = statistics.median(t["train_rounds_ms"])
        rows[name]["latency_spread"] = _spread(t["latency_rounds_ms"])
        rows[name]["train_spread"] = _spread(t["train_rounds_ms"])
    if progress:
        progress("LiMoDE training steps with coefficient replay")
    replay_ms = replay_step_times(models, s, device, train_batch, rounds, amp, experts)
    for pol, _ in models.values():
        pol.to("cpu")
    # coefficient replay memory of one task, fp16: the learner stores replay_tokens_per_window
    # router inputs per layer for each training window, at most replay_tokens; with no cap, a task
    # of REPLAY_WINDOWS windows (ER's 1,000, LIBERO's memory per task) is what is reported
    lc = s.cfg.learners["limode"]
    stored = lc.replay_tokens or REPLAY_WINDOWS * lc.replay_tokens_per_window
    pol, lb = models["limode_stage2_10"]
    for b in lb:
        b.remember(torch.randn(stored, b.base.in_features))
    replay = sum(b.memory_bytes()[0] for b in lb)
    def ratio(name, key):  # per round against TAIL's time in the same round, then the median over rounds
        per = [a / b for a, b in zip(timed[name][key], timed["tail"][key])]
        return statistics.median(per), _spread(per)

    ratios, spreads = {}, {}
    for name, r in rows.items():
        (lat_r, lat_s), (tr_r, tr_s) = ratio(name, "latency_rounds_ms"), ratio(name, "train_rounds_ms")
        ratios[name] = {"inference_latency": lat_r, "train_step": tr_r,
                        "flops": r["flops_per_step"] / rows["tail"]["flops_per_step"]}
        spreads[name] = {"inference_latency": lat_s, "train_step": tr_s}
    noisy = sorted({n for n, sp in spreads.items() for v in sp.values() if v > SPREAD_WARN})
    # cost against the number of tasks learned: per round against the first expert count in the
    # same round (the key "vs_10": 10 is the first by default)
    scaling = []
    base = f"limode_stage2_{experts[0]}"
    for n in experts:
        name, pol = f"limode_stage2_{n}", models[f"limode_stage2_{n}"][0]
        scaling.append({"experts": n, "control_step_ms": rows[name]["latency_ms"], "train_step_ms": rows[name]["train_step_ms"],
                        "model_mb": _model_mb(pol), "replay_mb_all_tasks": (n - 1) * replay / 2**20,
                        "train_step_replay_ms": statistics.median(replay_ms[n]["replay"]),
                        "replay_vs_plain": _round_ratio(replay_ms[n]["replay"], replay_ms[n]["plain"]),
                        "train_step_replay_split_ms": statistics.median(replay_ms[n]["replay_split"]),
                        "vs_10": {"control_step": _round_ratio(timed[name]["latency_rounds_ms"], timed[base]["latency_rounds_ms"]),
                                  "train_step": _round_ratio(timed[name]["train_rounds_ms"], timed[base]["train_rounds_ms"]),
                                  "train_step_replay": _round_ratio(replay_ms[n]["replay"], replay_ms[experts[0]]["replay"]),
                                  "train_step_replay_split": _round_ratio(replay_ms[n]["replay_split"],
                                                                          replay_ms[experts[0]]["replay_split"])}})
    res = {"preset": preset, "device": _device_name(device), "provenance": provenance(), "threads": torch.get_num_threads(),
           "history": s.cfg.policy.history, "train_batch": train_batch, "compile": compile, "bf16_autocast": amp,
           "clip": s.clip, "clip_pretrained": s.clip_pretrained, "rounds": rounds, "models": rows, "ratios": ratios,
           "ratio_spreads": spreads, "noisy": noisy,
           "ratios_vs_tail": {k: ratios["limode_stage2_10"][k] for k in ("inference_latency", "train_step", "flops")},
           "replay_mb_per_task": replay / 2**20, "replay_rows_per_task": stored, "scaling": scaling}
    if throughput if throughput is not None else preset == "small":
        res["data_loader"] = data_loader_throughput(s, rows["limode_stage2_10"]["train_step_ms"] / 1e3, 32)
        res["eval_episodes"] = eval_episodes
        res["eval_episodes_per_s"] = (eval_throughput(models["limode_stage2_10"][0], eval_workers, eval_episodes)
                                      if preset == "small" else None)
        res["env_step"] = env_step_cost() if preset == "small" else None
        res["pool_start"] = pool_start_cost(rounds=rounds) if preset == "small" else None
    return res


def _shapes_of(cfg: RunConfig):
    from limode.benchmarks import get_benchmark

    return get_benchmark(cfg.benchmark).obs_shapes(cfg.policy.obs_mode, cfg.policy.image_size)


def _device_name(device: str) -> str:
    if device.startswith("cuda"):
        return f"cuda ({torch.cuda.get_device_name()})"
    return f"cpu ({os.cpu_count()} cores)"


def format_bench(res: dict) -> str:
    head = f"bench preset {res['preset']} on {res['device']}, {res['threads']} threads, train batch {res['train_batch']}"
    if res.get("clip"):
        head += f"; CLIP: {res['clip']} ({'pretrained weights' if res['clip_pretrained'] else 'random init, same size'})"
    lines = [head, f"{'model':<18} {'trainable':>11} {'total':>12} {'GFLOPs/step':>11} {'latency ms':>11} "
                   f"{'no-cache ms':>11} {'train ms':>9} {'lat/TAIL':>9} {'train/TAIL':>10}"]
    for name, r in res["models"].items():
        q = res["ratios"][name]
        lines.append(f"{name:<18} {r['trainable_params']:>11,} {r['total_params']:>12,} {r['flops_per_step'] / 1e9:>11.4f} "
                     f"{r['latency_ms']:>11.2f} {r['latency_full_window_ms']:>11.2f} {r['train_step_ms']:>9.1f} "
                     f"{q['inference_latency']:>9.2f} {q['train_step']:>10.2f}")
    lines.append(f"times: median of {res['rounds']} interleaved rounds; ratios: median of the per-round ratios "
                 f"(spread = (max - min) / median over rounds)")
    sp = res["ratio_spreads"]["limode_stage2_10"]
    q = res["ratios"]["limode_stage2_10"]
    lines.append(f"LiMoDE-10 / TAIL: latency {q['inference_latency']:.2f}x (spread {sp['inference_latency']:.0%}), "
                 f"training step {q['train_step']:.2f}x (spread {sp['train_step']:.0%})")
    if res.get("scaling"):
        lines.append("cost against tasks learned (LiMoDE with n lifelong experts; ratios per round against n = "
                     f"{res['scaling'][0]['experts']}):")
        for e in res["scaling"]:
            lines.append(f"  {e['experts']:>4} experts: control step {e['control_step_ms']:.2f} ms "
                         f"({e['vs_10']['control_step']:.2f}x), training step {e['train_step_ms']:.1f} ms "
                         f"({e['vs_10']['train_step']:.2f}x), with L_RS over the {e['experts'] - 1} earlier tasks "
                         f"{e['train_step_replay_ms']:.1f} ms ({e['vs_10']['train_step_replay']:.2f}x; "
                         f"{e['replay_vs_plain']:.2f}x its step without), with L_RS split "
                         f"(replay_split) {e['train_step_replay_split_ms']:.1f} ms "
                         f"({e['vs_10']['train_step_replay_split']:.2f}x), weights {e['model_mb']:.1f} MB, "
                         f"replay memory of the earlier tasks {e['replay_mb_all_tasks']:.0f} MB")
    if res["noisy"]:
        lines.append(f"WARNING: ratios of {', '.join(res['noisy'])} vary by more than {SPREAD_WARN:.0%} between "
                     f"rounds: the machine was busy; rerun on a quiet machine or with --threads 1")
    lines.append(f"replay memory (LiMoDE router inputs and coefficients): {res['replay_mb_per_task']:.2f} MB per task "
                 f"of {res.get('replay_rows_per_task', '?')} stored windows")
    if res.get("data_loader"):
        d = res["data_loader"]
        lines.append(f"data loader: {d['samples_per_s']:,.0f} samples/s; LiMoDE-10 training consumes "
                     f"{d['consumed_per_s']:,.0f}/s ({d['headroom']:.1f}x headroom)")
    if res.get("eval_episodes_per_s"):
        lines.append("evaluation (Meta-World reach, 100 steps): " + ", ".join(
            f"{w} worker{'s' if w != '1' else ''} {v:.2f} episodes/s" for w, v in res["eval_episodes_per_s"].items()))
    if res.get("env_step"):
        e = res["env_step"]
        lines.append(f"Meta-World env step ({e['task']}, expert actions): {e['metaworld_ms']:.3f} ms with its own contact "
                     f"check, {e['limode_ms']:.3f} ms with limode's ({e['ratio']:.2f}x)")
    if res.get("pool_start"):
        p = res["pool_start"]
        lines.append(f"a pool of {p['workers']} job workers ready: {p['spawn_s']:.2f} s spawned, "
                     f"{p['fork_server_s']:.2f} s as limode starts them ({p['ratio']:.1f}x; this process's first limode pool "
                     f"{p['first_pool_s']:.2f} s)")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------- serving
def serve_bench(clients=(1, 8, 32), steps: int = 40, progress=lambda name: None) -> dict:
    """`limode bench --serve`: the small preset's LiMoDE (stage 2, 5 experts) behind `limode serve`
    on loopback; n clients each run `steps` control steps at once. Per count: round-trip latency
    percentiles seen by the clients, throughput, the server's mean batch, and the in-process
    control step of the same policy at batch 1 measured in the same run."""
    import tempfile
    import threading
    from pathlib import Path

    from limode.checkpoint import save_checkpoint
    from limode.policy.adapters import adapter_spec
    from limode.serve import Client, PolicyServer, ServeConfig

    s = setup("small")
    pol, _ = _adapted("limode", s.cfg, _policy(s.cfg, s.shapes, s.action_dim, "dymoes"), 5)
    pol.eval()
    rng = np.random.default_rng(0)
    obs = [{k: rng.normal(size=v).astype(np.float32) for k, v in s.shapes.items()} for _ in range(steps)]
    task = s.cfg.lifelong_tasks[0]
    out: dict = {"policy": "small preset, LiMoDE stage 2 with 5 experts", "steps_per_client": steps, "clients": {}}
    with tempfile.TemporaryDirectory() as d:
        save_checkpoint(pol, Path(d), adapter_spec(pol), benchmark=s.cfg.benchmark,
                        tasks=list(s.cfg.lifelong_tasks), method="limode")
        server = PolicyServer(d, ServeConfig(port=0, threads=torch.get_num_threads())).start()
        try:
            with torch.no_grad():  # the in-process control step the served one wraps
                lang = server._resolve_task(task, None)[1][None]
                frame = {k: torch.from_numpy(v)[None] for k, v in obs[0].items()}
                rp = RolloutPolicy(server.policy, lang)
                rp.observe(frame)
                out["in_process_ms"] = _median_time(lambda: (rp.observe(frame), rp.act()), 50, 5) * 1000
            for n in clients:
                progress(f"serve, {n} clients")
                lat: list[float] = []
                lock, barrier, errors = threading.Lock(), threading.Barrier(n + 1), []

                def client():
                    try:
                        with Client(server.url) as c:
                            c.reset(task=task)
                            c.act(obs[0])  # warm the connection
                            barrier.wait(60)
                            mine = []
                            for o in obs:
                                t = time.perf_counter()
                                c.act(o)
                                mine.append((time.perf_counter() - t) * 1000)
                            with lock:
                                lat.extend(mine)
                    except Exception as e:  # noqa: BLE001 (reported in the output)
                        errors.append(repr(e))
                        barrier.abort()

                threads = [threading.Thread(target=client) for _ in range(n)]
                for t in threads:
                    t.start()
                b0 = dict(server.stats)
                barrier.wait(60)
                t0 = time.perf_counter()
                for t in threads:
                    t.join()
                wall = time.perf_counter() - t0
                if errors:
                    raise RuntimeError(f"serve bench with {n} clients: {errors[0]}")
                reqs = server.stats["requests"] - b0["requests"]
                out["clients"][n] = {"p50_ms": float(np.percentile(lat, 50)), "p90_ms": float(np.percentile(lat, 90)),
                                     "p99_ms": float(np.percentile(lat, 99)), "throughput_per_s": n * steps / wall,
                                     "mean_batch": reqs / max(1, server.stats["batches"] - b0["batches"])}
        finally:
            server.stop()
    return out


def format_serve(res: dict) -> str:
    lines = [f"limode serve on loopback: {res['policy']}; in-process control step (batch 1) "
             f"{res['in_process_ms']:.2f} ms",
             f"{'clients':>7} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'steps/s':>9} {'mean batch':>10}"]
    for n, r in res["clients"].items():
        lines.append(f"{n:>7} {r['p50_ms']:>8.2f} {r['p90_ms']:>8.2f} {r['p99_ms']:>8.2f} "
                     f"{r['throughput_per_s']:>9.0f} {r['mean_batch']:>10.1f}")
    return "\n".join(lines)
