"""The paper's tools as commands: `ablate`, `sweep`, `analyze`, `report`, `bench`. Each parses its
flags and calls its engine in `limode.tools` (or `limode.eval.html`)."""
from __future__ import annotations

import sys
from pathlib import Path

from limode.cli.options import add_field_flag, csv, ints
from limode.typed import int_in, ints_in
from limode.config import PRESETS


def cmd_ablate(args) -> None:
    from limode.tools.ablations import ablate, format_ablations

    out = ablate(Path(args.run_dir), csv(args.rows) if args.rows else None, args.tasks, args.jobs, preset=args.preset)
    print(format_ablations(out))
    print(f"wall time {out['wall_s']:.0f} s; written {out['table']}")


def cmd_sweep(args) -> None:
    from limode.tools.sweep import format_sweep, resolve_axes, resolve_cells, sweep

    tables = csv(args.table) if args.table else ()
    axes, cells = resolve_axes(args.grid, tables), resolve_cells(args.grid, tables)
    out = Path(args.out or f"runs/sweep-{args.preset or 'quick'}")
    res = sweep(args.preset or "quick", axes, out, ints(args.seeds) if args.seeds else None,
                csv(args.methods) if args.methods else None, args.address, args.cpus,
                progress=lambda m: print(m, flush=True), common=args.set, cells=cells)
    print(format_sweep(res))
    print(f"written {out / 'sweep.json'} and {out / 'report' / 'report.html'}")


def cmd_analyze(args) -> None:
    import torch

    from limode.tools.analyze import analyze, format_summary

    torch.set_num_threads(args.threads or 1)
    out = Path(args.out or Path(args.checkpoint) / "analysis")
    summary = analyze(Path(args.checkpoint), csv(args.task) if args.task else None, args.episodes, out, args.max_steps)
    print(format_summary(summary))
    print(f"figures and routing.json in {out}")


def cmd_report(args) -> None:
    from limode.eval.html import report_dir, write_report

    dirs = [Path(d) for d in args.run_dirs]
    out = report_dir(dirs, Path(args.out) if args.out else None)  # every run read before any analysis runs
    if args.analyze > 0:
        from limode.tools.analyze import analyze_missing

        analyze_missing(dirs, args.analyze)
    path = write_report(dirs, out)
    print(f"written {path} (and its figures as PNG in {path.parent})")


def cmd_bench(args) -> None:
    import torch

    from limode.tools import bench

    if args.json:
        from limode.utils import check_output_file

        check_output_file(Path(args.json), "--json")  # before minutes of measuring
    torch.set_num_threads(args.threads or 2)
    progress = lambda name: print(f"measuring {name} ...", file=sys.stderr, flush=True)  # noqa: E731
    if args.serve:
        res = bench.serve_bench(progress=progress)
        print(bench.format_serve(res))
    else:
        res = bench.run_bench(args.preset, repeats=args.repeats, rounds=args.rounds, device=args.device,
                              train_batch=args.train_batch, compile=args.compile,
                              throughput=False if args.no_throughput else None, clip=args.clip, progress=progress,
                              eval_episodes=args.eval_episodes,
                              **{k: v for k in ("experts", "eval_workers") if (v := getattr(args, k)) is not None})
        print(bench.format_bench(res))
    if args.json:
        from limode.utils import write_json_atomic

        write_json_atomic(Path(args.json), res)
        print(f"written {args.json}")


def register(sub, methods: list[str]) -> None:
    from limode.tools.ablations import PAPER_ROWS, REPLAY_ROWS, ROWS
    from limode.tools.sweep import GRIDS, ONE_AT_A_TIME

    p = sub.add_parser("ablate", help="the paper's stage-2 ablations: LiMoDE re-run with one switch changed per "
                       "row, from a finished run's pre-trained checkpoints and settings")
    p.add_argument("run_dir", help="a `limode run` directory (its results.json and pretrain/ are reused)")
    p.add_argument("--rows", help=f"comma-separated rows (default: the paper's: {', '.join(PAPER_ROWS)}; also "
                   f"{', '.join(r for r in ROWS if r not in PAPER_ROWS)}; `replay`: {', '.join(REPLAY_ROWS)})")
    p.add_argument("--preset", choices=sorted(PRESETS),
                   help="the run's preset, for a run still in progress (default: its results.json)")
    p.add_argument("--tasks", type=int_in(1), help="run every row on the first N lifelong tasks only")
    p.add_argument("--jobs", type=int_in(1), default=2, help="parallel processes, 1 torch thread each (default 2)")
    p.set_defaults(fn=cmd_ablate)

    p = sub.add_parser("sweep", help="a grid of config changes x seeds, one run directory per cell, cells in "
                       "parallel on Ray (local by default), then one table and one report")
    p.add_argument("--preset", choices=sorted(PRESETS), help="preset every cell starts from (default: quick)")
    p.add_argument("--grid", action="append", default=[], metavar="SECTION.FIELD=V1,V2",
                   help="an axis of the grid (repeat for more; cells are their product)")
    p.add_argument("--table", help=f"named grids, comma-separated: {', '.join(GRIDS)}; or one change at a time: "
                   f"{', '.join(ONE_AT_A_TIME)} (the preset's settings, then each change alone)")
    add_field_flag(p, "--seeds")
    add_field_flag(p, "--methods", f"; of: {', '.join(methods)}")
    p.add_argument("--address", help="an existing Ray cluster (default: start a local one)")
    p.add_argument("--cpus", type=int_in(1), help="CPUs of the local Ray instance, one cell each (default 2)")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="a setting for every cell (as in `limode run --set`)")
    p.add_argument("--out", help="sweep directory (default: runs/sweep-<preset>)")
    p.set_defaults(fn=cmd_sweep)

    p = sub.add_parser("analyze", help="how a DyMoES / LiMoDE checkpoint routes while it acts: threshold and "
                       "K per phase, expert activation, LiMoEAM coefficients per task, K against visual dynamics")
    p.add_argument("checkpoint", help="checkpoint directory (a DyMoES pre-training or a LiMoDE lifelong one)")
    p.add_argument("--task", help="comma-separated tasks (default: those the checkpoint learned)")
    p.add_argument("--episodes", type=int_in(1), default=3, help="episodes per task (default 3)")
    p.add_argument("--max-steps", type=int_in(1), help="step cap per episode (default: the benchmark's)")
    p.add_argument("--threads", type=int_in(1), help="torch threads (default 1)")
    p.add_argument("--out", help="output folder (default: CHECKPOINT/analysis)")
    p.set_defaults(fn=cmd_analyze)

    p = sub.add_parser("report", help="an HTML report (figures embedded, PNGs beside it) of one or several "
                       "finished runs: metric table, bars, success matrices, learning curves, configs")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR", help="run directories holding results.json")
    p.add_argument("--out", help="output folder (default: RUN_DIR/report for one run; required for several)")
    p.add_argument("--analyze", type=int_in(0), default=0, metavar="EPISODES",
                   help="first run `limode analyze` with this many episodes per task on every final LiMoDE "
                        "checkpoint without an analysis (default 0: include only existing analyses)")
    p.set_defaults(fn=cmd_report)

    p = sub.add_parser("bench", help="parameters, FLOPs, latency and training-step time of TAIL, the dense "
                       "backbone and LiMoDE (stage 1, stage 2 with 1 to 100 experts), ratios against TAIL")
    p.add_argument("--preset", default="small", choices=("small", "paper"),
                   help="small: the policy the CPU presets train; paper: CLIP ViT-B/32 at the paper's sizes")
    p.add_argument("--json", help="also write the results to this JSON file")
    p.add_argument("--repeats", type=int_in(1), default=50, help="timed inference runs per model (median reported)")
    p.add_argument("--rounds", type=int_in(1), default=5,
                   help="interleaved rounds: every model is timed once per round (default 5); medians over rounds")
    p.add_argument("--threads", type=int_in(1), help="torch threads (default 2)")
    p.add_argument("--device", help="cpu or cuda (default: cuda when available)")
    p.add_argument("--train-batch", type=int_in(1), help="training-step batch (default 32; paper preset on a CPU: 2)")
    p.add_argument("--compile", action="store_true", help="torch.compile the control step")
    p.add_argument("--eval-episodes", type=int_in(1), default=8,
                   help="episodes per worker count of the evaluation row (default 8; timed after one warm-up pass)")
    p.add_argument("--experts", type=ints_in(2), metavar="N,N,...",
                   help="lifelong expert counts of the cost-against-tasks rows (default 10,30,100)")
    p.add_argument("--eval-workers", type=ints_in(1), metavar="W,W,...",
                   help="rollout-worker counts of the evaluation row (default 1,2,4)")
    p.add_argument("--no-throughput", action="store_true",
                   help="skip the data-loader, evaluation, env-step and pool-start rows")
    p.add_argument("--serve", action="store_true", help="instead: `limode serve` on loopback, latency percentiles "
                   "and throughput at 1 / 8 / 32 clients")
    p.add_argument("--clip", help="paper preset: CLIP weights folder, or random-B/32 / random-B/16 / tiny "
                   "(default: $LIMODE_CLIP or the local cache's openai/clip-vit-base-patch32, else random-B/32)")
    p.set_defaults(fn=cmd_bench)
