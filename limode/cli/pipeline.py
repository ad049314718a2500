"""The pipeline's commands: `run`, `demos`, `pretrain`, `lifelong`, `eval`, `serve`. Each parses
its flags and calls one engine function (`limode.engine`, `limode.recording`, `limode.eval.checkpoint_eval`,
`limode.serve`), the same one the Python API and the tests call."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from limode.cli.options import (add_common, add_config_flags, add_field_flag, build_config, config_from_flags, csv,
                                int_in, resumed)


def cmd_run(args) -> None:
    from limode.eval.report import format_fit, format_table
    from limode.engine.run import run

    if args.resume:
        cfg, options = resumed(args)
        out, pretrained = Path(args.resume), options.get("pretrained")
    else:
        cfg = build_config(args)
        out, pretrained = Path(args.out or f"runs/{cfg.name}"), args.pretrained
    args.resume_hint, args.run_dir = f"limode run --resume {out}", out
    results = run(cfg, out, Path(pretrained) if pretrained else None, resume=bool(args.resume))
    print(format_table(results))
    if fit := format_fit(results):
        print(fit)
    print(f"wall time {results['wall_s']:.0f} s; results in {out / 'results.json'}")


def cmd_demos(args) -> None:
    from limode.recording import format_recording, record_demos

    summary = record_demos(build_config(args), args.benchmark, csv(args.tasks) if args.tasks else None, args.split,
                           args.n, args.out, args.format, args.image_size, args.action_noise)
    print(format_recording(summary))
    missing = len(summary["tasks"]) - len(summary["paths"])
    if missing:
        raise ValueError(f"{missing} task(s) have no demonstrations (listed above)")


def cmd_pretrain(args) -> None:
    from limode.engine.pretrain import run_pretrain

    cfg = build_config(args)
    if args.tasks:
        cfg.base_tasks = csv(args.tasks)
    run_pretrain(cfg, args.backbone, args.seed, Path(args.out or f"runs/{cfg.name}"))


def cmd_lifelong(args) -> None:
    from limode.config import reject_stage1_settings
    from limode.eval.report import format_fit, format_table
    from limode.engine.run import run_lifelong

    if args.resume:
        cfg, opts = resumed(args)
        out = Path(args.resume)
    else:
        reject_stage1_settings(args.set)
        cfg = build_config(args)
        if args.tasks:
            cfg.lifelong_tasks = csv(args.tasks)
        out, opts = Path(args.out or f"runs/{cfg.name}-lifelong"), {"method": args.method, "seed": args.seed}
    args.resume_hint, args.run_dir = f"limode lifelong --resume {out}", out
    results = run_lifelong(cfg, out, opts["method"], opts["seed"], Path(args.checkpoint) if args.checkpoint else None,
                           resume=bool(args.resume))
    method, seed = next(iter(results["methods"])), results["seeds"][0]
    print(format_table(results))
    if fit := format_fit(results):
        print(fit)
    print(f"results in {out / 'results.json'}; final checkpoint in {out / method / f'seed{seed}'}")


def cmd_eval(args) -> None:
    import numpy as np

    from limode.eval.checkpoint_eval import check_benchmark, evaluate
    from limode.sections import api_key_from_env

    if args.json:
        from limode.utils import check_output_file

        check_output_file(Path(args.json), "--json")  # before any rollout
    # a benchmark asked for (a preset, --set benchmark=...) must be the checkpoint's; by default its own is used
    if args.preset and args.checkpoint and not args.server:  # before the preset is built (LIBERO's reads LIBERO)
        from limode.checkpoint import read_spec
        from limode.config import preset_benchmark

        check_benchmark(read_spec(Path(args.checkpoint)).get("benchmark"), str(Path(args.checkpoint) / "config.json"),
                        preset_benchmark(args.preset), f"--preset {args.preset}")
    cfg = build_config(args)
    chosen = ([f"--preset {args.preset}"] if args.preset else []) + \
        [f"--set {s}" for s in args.set if s.split("=", 1)[0].strip() == "benchmark"]
    res = evaluate(cfg, args.checkpoint, args.server, csv(args.tasks) if args.tasks else None, args.max_steps,
                   api_key_from_env(args.api_key), lambda t, r: print(f"{t:<28} success {r:.2f}"),
                   ", ".join(chosen) or None)
    rows = res["success"]
    print(f"mean success {np.mean(list(rows.values())):.3f} over {len(rows)} tasks, {cfg.eval.episodes} episodes each")
    if args.json:
        from limode.utils import write_json_atomic

        write_json_atomic(Path(args.json), res)


def cmd_serve(args) -> None:
    import logging

    from limode.serve.server import serve_forever
    from limode.sections import ServeConfig, api_key_from_env

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cfg = config_from_flags(args, ServeConfig, api_key=api_key_from_env(args.api_key))

    def ready(s):
        print(f"limode serve: {s.checkpoint} on ws://{cfg.host}:{s.port} (GET /healthz; "
              f"{'API key required' if cfg.api_key else 'no API key'}); Ctrl-C stops", flush=True)

    serve_forever(args.checkpoint, cfg, ready)
    print("limode serve: stopped", file=sys.stderr)


class _DeprecatedEpisodes(argparse.Action):
    """`limode demos --episodes N`: the old name of --demos-per-task, kept for one release with a
    one-line note on stderr."""

    def __call__(self, parser, namespace, values, option_string=None):
        print("limode demos: --episodes is deprecated here, use --demos-per-task (elsewhere --episodes counts "
              "evaluation episodes)", file=sys.stderr)
        setattr(namespace, self.dest, values)


def register(sub, methods: list[str]) -> None:
    from limode.sections import DataConfig, ServeConfig  # not limode.serve: building the parser needs no websockets
    from limode.utils import DEVICES

    p = sub.add_parser("run", help="the whole pipeline: demos, pre-training, lifelong learning for every method, "
                       "metrics table, results.json and heatmaps")
    add_common(p)
    p.add_argument("--out", help="run directory (default: runs/<preset>)")
    add_field_flag(p, "--methods", f"; of: {', '.join(methods)}")
    add_field_flag(p, "--seeds")
    add_field_flag(p, "--jobs", type=int)
    add_field_flag(p, "--device", choices=DEVICES)
    p.add_argument("--pretrained", metavar="RUN_DIR", help="use RUN_DIR/pretrain/<backbone>-seed<s> (made with the "
                   "same settings) instead of pre-training again; RUN_DIR must hold every backbone the methods and "
                   "seeds need")
    p.add_argument("--resume", metavar="RUN_DIR", help="continue the stopped run in RUN_DIR with its own settings "
                   "(run.json): finished pre-trainings, tasks and jobs are kept, the results equal an uninterrupted run's")
    p.set_defaults(fn=cmd_run)

    p = sub.add_parser("demos", help="generate scripted-expert demonstrations (hdf5, one file per task; resumable)")
    add_common(p, eval_episodes=False)
    p.add_argument("--benchmark", default="metaworld", help="benchmark name (default: metaworld)")
    p.add_argument("--tasks", help="comma-separated task names or indices into the split (default: the whole split)")
    p.add_argument("--split", "--suite", dest="split", help="task split: cw10 (default), base or mt50 on metaworld; "
                   "libero_object (default), libero_spatial, libero_goal, libero_10 or libero_90 on libero")
    p.add_argument("--image-size", type=int_in(1), help="camera image size in image mode (LIBERO default 128)")
    # before --demos-per-task: its default (SUPPRESS) leaves --demos-per-task's in place
    p.add_argument("--episodes", type=int_in(1), default=argparse.SUPPRESS, dest="n", metavar="N",
                   action=_DeprecatedEpisodes, help="deprecated name of --demos-per-task, removed in the next "
                   "release (--episodes counts evaluation episodes in every other command)")
    p.add_argument("--demos-per-task", type=int_in(1), default=DataConfig.demos_per_task, dest="n", metavar="N",
                   help=f"successful scripted-expert demos recorded per task (default {DataConfig.demos_per_task}, "
                   "whatever the preset's data.demos_per_task)")
    p.add_argument("--out", help="output folder (default: the cache or --data-dir)")
    p.add_argument("--format", choices=("hdf5", "lerobot"), default="hdf5",
                   help="hdf5 (one file per task, LIBERO layout) or lerobot (a LeRobotDataset v3.0 folder at --out)")
    add_field_flag(p, "--action-noise", type=float)
    p.set_defaults(fn=cmd_demos)

    p = sub.add_parser("pretrain", help="stage 1: multi-task pre-training on the base tasks")
    add_common(p)
    p.add_argument("--backbone", default="dymoes", choices=("dymoes", "dense"),
                   help="dymoes (LiMoDE) or dense (the baselines' backbone)")
    p.add_argument("--tasks", help="comma-separated base tasks (default: the preset's)")
    p.add_argument("--seed", type=int_in(0), default=0)
    add_field_flag(p, "--device", choices=DEVICES)
    p.add_argument("--out", help="run directory; the checkpoint goes to OUT/pretrain/<backbone>-seed<seed>")
    p.set_defaults(fn=cmd_pretrain)

    p = sub.add_parser("lifelong", help="stage 2: one method over the lifelong task sequence from a checkpoint")
    add_common(p)
    p.add_argument("--checkpoint", help="pre-trained checkpoint directory (from `limode pretrain`); required "
                   "unless --resume")
    p.add_argument("--method", default="limode", help=f"one of: {', '.join(methods)} (default limode)")
    p.add_argument("--tasks", help="comma-separated lifelong tasks in order (default: the preset's)")
    p.add_argument("--seed", type=int_in(0), default=0)
    add_field_flag(p, "--device", choices=DEVICES)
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
    p.add_argument("--max-steps", type=int_in(1), help="step cap per episode")
    p.add_argument("--json", help="also write the success rates to this JSON file")
    p.set_defaults(fn=cmd_eval)

    p = sub.add_parser("serve", help="serve a checkpoint over WebSocket (msgpack, openpi's wire convention), "
                       "batching concurrent clients")
    p.add_argument("checkpoint", help="checkpoint directory (config.json + model.safetensors)")
    add_config_flags(p, ServeConfig)
    p.set_defaults(fn=cmd_serve)
