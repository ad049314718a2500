"""Command line: `limode run | demos | pretrain | lifelong | eval | ablate | sweep | analyze | report | bench`.

Every command starts from a preset (`--preset`, default `quick`) and maps its flags onto the
RunConfig fields; `--set section.field=value` reaches any other field (e.g. the ablations:
`--set dymoes.routing=top_k`, `--set limode.frozen_router=true`; a learner's own settings are the
section named after it: `--set er.memories_per_task=500`, `--set tail.rank=16`).
"""
from __future__ import annotations

import argparse
import sys
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from limode.config import PRESETS, RunConfig, apply_set, get_preset


def _csv(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def _ints(s: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in _csv(s))
    except ValueError:
        raise ValueError(f"--seeds: expected comma-separated integers, got {s!r}") from None


def _int_in(low: int, high: int | None = None):
    """An argparse type: an integer in [low, high]; anything else is a usage error naming the flag."""
    def parse(raw: str) -> int:
        try:
            v = int(raw)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {raw!r}") from None
        if v < low or (high is not None and v > high):
            raise argparse.ArgumentTypeError(f"must be {'>= ' + str(low) if high is None else f'in [{low}, {high}]'}, "
                                             f"got {v}")
        return v
    return parse


def add_common(p: argparse.ArgumentParser, eval_episodes: bool = True) -> None:
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="named configuration to start from (default: quick)")
    p.add_argument("--data-dir", help="folder of demo hdf5 files (default: $LIMODE_CACHE/demos/<benchmark>)")
    p.add_argument("--obs-mode", choices=("state", "image"), help="observations: state vectors or camera images")
    if eval_episodes:
        p.add_argument("--episodes", type=int, help="evaluation episodes per task")
    p.add_argument("--workers", type=int, help="parallel rollout / demo worker processes")
    p.add_argument("--threads", type=int, help="torch threads in the main process")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. dymoes.routing=top_k, lifelong.epochs=4")


def build_config(args) -> RunConfig:
    cfg = get_preset(args.preset or "quick")
    if getattr(args, "data_dir", None):
        cfg.data.data_dir = args.data_dir
    if getattr(args, "obs_mode", None):
        cfg.policy.obs_mode = args.obs_mode
    if getattr(args, "episodes", None) is not None and args.cmd != "demos":
        cfg.eval.episodes = args.episodes
    if getattr(args, "workers", None) is not None:
        cfg.eval.workers = args.workers
    if getattr(args, "threads", None) is not None:
        cfg.threads = args.threads
    if getattr(args, "jobs", None) is not None:
        cfg.jobs = args.jobs
    if getattr(args, "methods", None):
        cfg.methods = _csv(args.methods)
    if getattr(args, "seeds", None):
        cfg.seeds = _ints(args.seeds)
    for s in getattr(args, "set", []):
        apply_set(cfg, s)
    cfg.__post_init__()
    return cfg


# ---------------------------------------------------------------------------- commands
_SETTINGS = ("preset", "data_dir", "obs_mode", "episodes", "workers", "threads", "jobs", "methods", "seeds", "set",
             "pretrained", "tasks", "checkpoint", "method", "seed", "out")


def resumed_config(args) -> tuple[RunConfig, dict]:
    """--resume DIR: the config and options the run in DIR started with; no other setting may be given."""
    from limode.rundir import read_run

    given = [f"--{k.replace('_', '-')}" for k in _SETTINGS
             if getattr(args, k, None) not in (None, [], args.defaults.get(k))]
    if given:
        raise ValueError(f"--resume takes every setting from {Path(args.resume) / 'run.json'}; drop {', '.join(given)}")
    d, options = read_run(Path(args.resume), args.cmd)
    try:
        return RunConfig.from_dict(d), options
    except (TypeError, ValueError) as e:
        raise ValueError(f"{Path(args.resume) / 'run.json'}: bad config ({e})") from None


def cmd_run(args) -> None:
    from limode.eval.report import format_table
    from limode.trainer import run

    if args.resume:
        cfg, options = resumed_config(args)
        out, pretrained = Path(args.resume), options.get("pretrained")
    else:
        cfg = build_config(args)
        out, pretrained = Path(args.out or f"runs/{cfg.name}"), args.pretrained
    args.resume_hint, args.run_dir = f"limode run --resume {out}", out
    results = run(cfg, out, Path(pretrained) if pretrained else None, resume=bool(args.resume))
    print(format_table(results))
    print(f"wall time {results['wall_s']:.0f} s; results in {out / 'results.json'}")


def cmd_demos(args) -> None:
    from limode.recording import format_recording, record_demos

    summary = record_demos(build_config(args), args.benchmark, _csv(args.tasks) if args.tasks else None, args.split,
                           args.n, args.out, args.format, args.image_size, args.action_noise)
    print(format_recording(summary))
    missing = len(summary["tasks"]) - len(summary["paths"])
    if missing:
        raise ValueError(f"{missing} task(s) have no demonstrations (listed above)")


def cmd_pretrain(args) -> None:
    from limode.trainer import run_pretrain

    cfg = build_config(args)
    if args.tasks:
        cfg.base_tasks = _csv(args.tasks)
    run_pretrain(cfg, args.backbone, args.seed, Path(args.out or f"runs/{cfg.name}"))


def cmd_lifelong(args) -> None:
    from limode.eval.report import format_table
    from limode.trainer import run_lifelong

    if args.resume:
        cfg, opts = resumed_config(args)
        out = Path(args.resume)
    else:
        for a in args.set:  # settings of the stage that made --checkpoint: they would be silently ignored
            if a.split("=", 1)[0].split(".")[0] in ("dymoes", "pretrain", "base_tasks", "baseline_backbone"):
                raise ValueError(f"--set {a}: pre-training settings do not apply to `limode lifelong`; the backbone "
                                 f"comes from --checkpoint (its config.json); set them on `limode pretrain` / `run`")
        cfg = build_config(args)
        if args.tasks:
            cfg.lifelong_tasks = _csv(args.tasks)
        out, opts = Path(args.out or f"runs/{cfg.name}-lifelong"), {"method": args.method, "seed": args.seed}
    args.resume_hint, args.run_dir = f"limode lifelong --resume {out}", out
    results = run_lifelong(cfg, out, opts["method"], opts["seed"], Path(args.checkpoint) if args.checkpoint else None,
                           resume=bool(args.resume))
    method, seed = next(iter(results["methods"])), results["seeds"][0]
    print(format_table(results))
    print(f"results in {out / 'results.json'}; final checkpoint in {out / method / f'seed{seed}'}")


def cmd_eval(args) -> None:
    import numpy as np

    from limode.evaluate import evaluate_checkpoint, evaluate_server

    cfg = build_config(args)
    tasks = _csv(args.tasks) if args.tasks else None
    show = lambda t, r: print(f"{t:<28} success {r:.2f}")  # noqa: E731
    if args.server:
        from limode.serve.server import api_key_from_env

        rows, meta = evaluate_server(cfg, args.server, tasks, args.max_steps, api_key_from_env(args.api_key), show)
        source = {"server": args.server, "checkpoint": meta.get("checkpoint")}
    elif args.checkpoint:
        rows, source = evaluate_checkpoint(cfg, Path(args.checkpoint), tasks, args.max_steps, show), {"checkpoint": str(args.checkpoint)}
    else:
        raise ValueError("--checkpoint is required (or --server URL to evaluate a served policy)")
    print(f"mean success {np.mean(list(rows.values())):.3f} over {len(rows)} tasks, {cfg.eval.episodes} episodes each")
    if args.json:
        from limode.utils import write_json_atomic

        write_json_atomic(Path(args.json), {**source, "success": rows})


def cmd_serve(args) -> None:
    import logging

    from limode.serve import ServeConfig
    from limode.serve.server import api_key_from_env, serve_forever

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = ServeConfig(host=args.host, port=args.port, task=args.task, api_key=api_key_from_env(args.api_key),
                      max_batch=args.max_batch, batch_window_ms=args.batch_window_ms, max_queue=args.max_queue,
                      max_message_bytes=args.max_message_bytes, max_connections=args.max_connections,
                      threads=args.threads)

    def ready(s):
        print(f"limode serve: {s.checkpoint} on ws://{cfg.host}:{s.port} (GET /healthz; "
              f"{'API key required' if cfg.api_key else 'no API key'}); Ctrl-C stops", flush=True)

    serve_forever(args.checkpoint, cfg, ready)
    print("limode serve: stopped", file=sys.stderr)


def cmd_ablate(args) -> None:
    from limode.tools.ablations import ablate, format_ablations

    out = ablate(Path(args.run_dir), _csv(args.rows) if args.rows else None, args.tasks, args.jobs,
                 preset=args.preset)
    print(format_ablations(out))
    print(f"wall time {out['wall_s']:.0f} s; written {Path(args.run_dir) / 'ablations.json'}")


def cmd_analyze(args) -> None:
    import torch

    from limode.tools.analyze import analyze, format_summary

    torch.set_num_threads(args.threads or 1)
    out = Path(args.out or Path(args.checkpoint) / "analysis")
    summary = analyze(Path(args.checkpoint), _csv(args.task) if args.task else None, args.episodes, out,
                      args.max_steps)
    print(format_summary(summary))
    print(f"figures and routing.json in {out}")


def cmd_sweep(args) -> None:
    from limode.tools.sweep import GRIDS, format_sweep, sweep

    axes = list(args.grid)
    for name in _csv(args.table) if args.table else ():
        if name not in GRIDS:
            raise ValueError(f"--table {name}: unknown; available: {', '.join(GRIDS)}")
        axes += GRIDS[name]
    if not axes:
        raise ValueError("nothing to sweep: give --grid section.field=v1,v2 or --table NAME")
    out = Path(args.out or f"runs/sweep-{args.preset or 'quick'}")
    res = sweep(args.preset or "quick", axes, out, _ints(args.seeds) if args.seeds else None,
                _csv(args.methods) if args.methods else None, args.address, args.cpus,
                progress=lambda m: print(m, flush=True), common=args.set)
    print(format_sweep(res))
    print(f"written {out / 'sweep.json'} and {out / 'report' / 'report.html'}")


def cmd_report(args) -> None:
    from limode.eval.html import write_report

    dirs = [Path(d) for d in args.run_dirs]
    if args.out:
        out = Path(args.out)
    elif len(dirs) == 1:
        out = dirs[0] / "report"
    else:
        raise ValueError("several run directories: say where the report goes with --out DIR")
    if args.analyze > 0:
        from limode.tools.analyze import analyze_missing

        analyze_missing(dirs, args.analyze)
    path = write_report(dirs, out)
    print(f"written {path} (and its figures as PNG in {out})")


def cmd_bench(args) -> None:
    import torch

    from limode.tools import bench

    torch.set_num_threads(args.threads or 2)
    progress = lambda name: print(f"measuring {name} ...", file=sys.stderr, flush=True)  # noqa: E731
    if args.serve:
        res = bench.serve_bench(progress=progress)
        print(bench.format_serve(res))
    else:
        res = bench.run_bench(args.preset, repeats=args.repeats, rounds=args.rounds, device=args.device,
                              train_batch=args.train_batch, compile=args.compile,
                              throughput=False if args.no_throughput else None, clip=args.clip, progress=progress)
        print(bench.format_bench(res))
    if args.json:
        from limode.utils import write_json_atomic

        write_json_atomic(Path(args.json), res)
        print(f"written {args.json}")


def _resume_hint(args) -> str | None:
    """The command that continues the failed run, when its directory was laid out."""
    run_dir = getattr(args, "run_dir", None)
    return args.resume_hint if run_dir is not None and (Path(run_dir) / "run.json").exists() else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="limode", description="LiMoDE: lifelong robot manipulation with a "
                                 "mixture of dynamic experts (pre-training with DyMoES, lifelong learning with LiMoEAM).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    from limode.learners import available

    methods = available()  # the registry, so a new learner appears in the help without an edit here

    p = sub.add_parser("run", help="the whole pipeline: demos, pre-training, lifelong learning for every method, "
                       "metrics table, results.json and heatmaps")
    add_common(p)
    p.add_argument("--out", help="run directory (default: runs/<preset>)")
    p.add_argument("--methods", help=f"comma-separated methods, of: {', '.join(methods)} (default: the preset's)")
    p.add_argument("--seeds", help="comma-separated seeds")
    p.add_argument("--jobs", type=int, help="parallel processes for the (seed, method) runs, 1 torch thread each "
                   "(default 1; results do not depend on the number of jobs > 1)")
    p.add_argument("--pretrained", metavar="RUN_DIR",
                   help="use RUN_DIR/pretrain/<backbone>-seed<s> (made with the same settings) instead of "
                        "pre-training again; missing ones are pre-trained")
    p.add_argument("--resume", metavar="RUN_DIR",
                   help="continue the stopped run in RUN_DIR with its own settings (run.json): finished "
                        "pre-trainings, tasks and jobs are kept, the results equal an uninterrupted run's")
    p.set_defaults(fn=cmd_run)

    p = sub.add_parser("demos", help="generate scripted-expert demonstrations (hdf5, one file per task; resumable)")
    add_common(p, eval_episodes=False)
    p.add_argument("--benchmark", default="metaworld", help="benchmark name (default: metaworld)")
    p.add_argument("--tasks", help="comma-separated task names or indices into the split (default: the whole split)")
    p.add_argument("--split", "--suite", dest="split",
                   help="task split: cw10 (default), base or mt50 on metaworld; libero_object (default), "
                        "libero_spatial, libero_goal, libero_10 or libero_90 on libero")
    p.add_argument("--image-size", type=_int_in(1), help="camera image size in image mode (LIBERO default 128)")
    p.add_argument("--episodes", type=_int_in(1), default=20, dest="n", help="successful demos per task (default 20)")
    p.add_argument("--out", help="output folder (default: the cache or --data-dir)")
    p.add_argument("--format", choices=("hdf5", "lerobot"), default="hdf5",
                   help="hdf5 (one file per task, LIBERO layout) or lerobot (a LeRobotDataset v3.0 folder at --out)")
    p.add_argument("--action-noise", type=float,
                   help="std of the noise on executed pose actions, labels kept clean (default: the "
                        "benchmark's, LIBERO 0.1, Meta-World 0)")
    p.set_defaults(fn=cmd_demos)

    p = sub.add_parser("pretrain", help="stage 1: multi-task pre-training on the base tasks")
    add_common(p)
    p.add_argument("--backbone", default="dymoes", choices=("dymoes", "dense"),
                   help="dymoes (LiMoDE) or dense (the baselines' backbone)")
    p.add_argument("--tasks", help="comma-separated base tasks (default: the preset's)")
    p.add_argument("--seed", type=_int_in(0), default=0)
    p.add_argument("--out", help="run directory; the checkpoint goes to OUT/pretrain/<backbone>-seed<seed>")
    p.set_defaults(fn=cmd_pretrain)

    p = sub.add_parser("lifelong", help="stage 2: one method over the lifelong task sequence from a checkpoint")
    add_common(p)
    p.add_argument("--checkpoint", help="pre-trained checkpoint directory (from `limode pretrain`); required "
                   "unless --resume")
    p.add_argument("--method", default="limode", help=f"one of: {', '.join(methods)} (default limode)")
    p.add_argument("--tasks", help="comma-separated lifelong tasks in order (default: the preset's)")
    p.add_argument("--seed", type=_int_in(0), default=0)
    p.add_argument("--out", help="run directory (default: runs/<preset>-lifelong)")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the stopped `limode lifelong` run in RUN_DIR")
    p.set_defaults(fn=cmd_lifelong)

    p = sub.add_parser("eval", help="roll out a checkpoint on held-out layouts")
    add_common(p)
    p.add_argument("--checkpoint", help="checkpoint directory (config.json + model.safetensors)")
    p.add_argument("--server", metavar="URL", help="instead of a checkpoint: a `limode serve` address "
                   "(ws://HOST:PORT); the same episodes, every action from the server")
    p.add_argument("--api-key", help="the server's API key (default: $LIMODE_API_KEY)")
    p.add_argument("--tasks", help="comma-separated tasks (default: those the checkpoint learned)")
    p.add_argument("--max-steps", type=_int_in(1), help="step cap per episode")
    p.add_argument("--json", help="also write the success rates to this JSON file")
    p.set_defaults(fn=cmd_eval)

    p = sub.add_parser("serve", help="serve a checkpoint over WebSocket (msgpack, openpi's wire convention), "
                       "batching concurrent clients")
    p.add_argument("checkpoint", help="checkpoint directory (config.json + model.safetensors)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=_int_in(0, 65535), default=8000, help="port (default 8000; 0 picks a free one)")
    p.add_argument("--task", help="task of connections that name none")
    p.add_argument("--api-key", help="require this key (header 'Authorization: Api-Key KEY'); "
                   "default: $LIMODE_API_KEY, none if unset")
    p.add_argument("--max-batch", type=_int_in(1), default=32, help="observations per batched forward (default 32)")
    p.add_argument("--batch-window-ms", type=float, default=2.0,
                   help="how long a batch waits for more clients' observations (default 2 ms)")
    p.add_argument("--max-queue", type=_int_in(1), default=256, help="pending observations before clients wait (default 256)")
    p.add_argument("--max-message-bytes", type=_int_in(1), default=4 << 20,
                   help="larger frames close their connection (default 4 MiB)")
    p.add_argument("--max-connections", type=_int_in(1), default=256, help="more are refused with 503 (default 256)")
    p.add_argument("--threads", type=_int_in(1), default=1, help="torch threads of the inference thread (default 1)")
    p.set_defaults(fn=cmd_serve)

    p = sub.add_parser("ablate", help="the paper's stage-2 ablations: LiMoDE re-run with one switch changed per "
                       "row, from a finished run's pre-trained checkpoints and settings")
    p.add_argument("run_dir", help="a `limode run` directory (its results.json and pretrain/ are reused)")
    p.add_argument("--rows", help="comma-separated rows (default: the paper's: default, dense, no-replay, top1, "
                   "top3, rank16, rank32, random-init; also lrs-only, post-only, replay-1, memory-small, "
                   "frozen-router, top-any; `replay`: Tab. 5's replay rows, memory size and top-k)")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="the run's preset, for a run still in progress (default: its results.json)")
    p.add_argument("--tasks", type=_int_in(1), help="run every row on the first N lifelong tasks only")
    p.add_argument("--jobs", type=_int_in(1), default=2, help="parallel processes, 1 torch thread each (default 2)")
    p.set_defaults(fn=cmd_ablate)

    p = sub.add_parser("sweep", help="a grid of config changes x seeds, one run directory per cell, cells in "
                       "parallel on Ray (local by default), then one table and one report")
    p.add_argument("--preset", choices=sorted(PRESETS), help="preset every cell starts from (default: quick)")
    p.add_argument("--grid", action="append", default=[], metavar="SECTION.FIELD=V1,V2",
                   help="an axis of the grid (repeat for more; cells are their product)")
    p.add_argument("--table", help="named grids, comma-separated: tab4a-routing, tab4a-threshold, tab4a-ranks, "
                   "tab4b-router, tab5-topk, tab5-rank, tab5-replay, tab5-history")
    p.add_argument("--seeds", help="comma-separated seeds (default: the preset's)")
    p.add_argument("--methods", help="comma-separated methods (default: the preset's)")
    p.add_argument("--address", help="an existing Ray cluster (default: start a local one)")
    p.add_argument("--cpus", type=_int_in(1), help="CPUs of the local Ray instance, one cell each (default 2)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="a setting for every cell (as in `limode run --set`)")
    p.add_argument("--out", help="sweep directory (default: runs/sweep-<preset>)")
    p.set_defaults(fn=cmd_sweep)

    p = sub.add_parser("analyze", help="how a DyMoES / LiMoDE checkpoint routes while it acts: threshold and "
                       "K per phase, expert activation, LiMoEAM coefficients per task, K against visual dynamics")
    p.add_argument("checkpoint", help="checkpoint directory (a DyMoES pre-training or a LiMoDE lifelong one)")
    p.add_argument("--task", help="comma-separated tasks (default: those the checkpoint learned)")
    p.add_argument("--episodes", type=_int_in(1), default=3, help="episodes per task (default 3)")
    p.add_argument("--max-steps", type=_int_in(1), help="step cap per episode (default: the benchmark's)")
    p.add_argument("--threads", type=_int_in(1), help="torch threads (default 1)")
    p.add_argument("--out", help="output folder (default: CHECKPOINT/analysis)")
    p.set_defaults(fn=cmd_analyze)

    p = sub.add_parser("report", help="an HTML report (figures embedded, PNGs beside it) of one or several "
                       "finished runs: metric table, bars, success matrices, learning curves, configs")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories holding results.json")
    p.add_argument("--out", help="output folder (default: RUN_DIR/report for one run; required for several)")
    p.add_argument("--analyze", type=_int_in(0), default=0, metavar="EPISODES",
                   help="first run `limode analyze` with this many episodes per task on every final LiMoDE "
                        "checkpoint without an analysis (default 0: include only existing analyses)")
    p.set_defaults(fn=cmd_report)

    p = sub.add_parser("bench", help="parameters, FLOPs, latency and training-step time of TAIL, the dense "
                       "backbone and LiMoDE (stage 1, stage 2 with 1/5/10 experts), ratios against TAIL")
    p.add_argument("--preset", default="small", choices=("small", "paper"),
                   help="small: the policy the CPU presets train; paper: CLIP ViT-B/32 at the paper's sizes")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--repeats", type=_int_in(1), default=50, help="timed inference runs per model (median reported)")
    p.add_argument("--rounds", type=_int_in(1), default=5,
                   help="interleaved rounds: every model is timed once per round (default 5); medians over rounds")
    p.add_argument("--threads", type=_int_in(1), help="torch threads (default 2)")
    p.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    p.add_argument("--train-batch", type=_int_in(1), help="training-step batch (default 32; paper preset on a CPU: 2)")
    p.add_argument("--compile", action="store_true", help="torch.compile the control step")
    p.add_argument("--no-throughput", action="store_true", help="skip the data-loader and evaluation rows")
    p.add_argument("--serve", action="store_true", help="instead: `limode serve` on loopback, latency percentiles "
                   "and throughput at 1 / 8 / 32 clients")
    p.add_argument("--clip", help="paper preset: CLIP weights folder, or random-B/32 / random-B/16 / tiny "
                   "(default: $LIMODE_CLIP or the local cache's openai/clip-vit-base-patch32, else random-B/32)")
    p.set_defaults(fn=cmd_bench)

    args = ap.parse_args(argv)
    args.defaults = {a.dest: a.default for a in sub.choices[args.cmd]._actions}
    from limode import distributed

    if distributed.launched() and args.cmd != "pretrain":
        print(f"limode {args.cmd}: error: only `limode pretrain` runs data-parallel under torchrun; run "
              f"`limode {args.cmd}` as one process", file=sys.stderr)
        return 2
    try:
        from limode.utils import route_mujoco_log

        route_mujoco_log(None)  # MuJoCo's warnings to stderr, not MUJOCO_LOG.TXT in the cwd (runs: into their dir)
        args.fn(args)
    except (ValueError, FileNotFoundError, IndexError) as e:
        print(f"limode {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # no space, read-only, name too long: the file and what to do, no traceback
        from limode.utils import describe_os_error

        print(f"limode {args.cmd}: error: {describe_os_error(e, _resume_hint(args))}", file=sys.stderr)
        return 2
    except BrokenProcessPool:
        hint = _resume_hint(args)
        print(f"limode {args.cmd}: error: a worker process died (out of memory, or killed)"
              + (f"; finished work is kept: continue with `{hint}`" if hint else "; run the command again"), file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        hint = _resume_hint(args)
        print(f"limode {args.cmd}: interrupted" + (f"; continue with `{hint}`" if hint else ""), file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
