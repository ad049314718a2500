"""Command line: `limode run | demos | pretrain | lifelong | eval | serve | ablate | sweep | analyze | report | bench`.

This package only parses and dispatches: `pipeline.py` and `tool_commands.py` declare each command's
flags and call its engine function; `options.py` holds what they share. Every command that trains
or evaluates starts from a preset (`--preset`, default `quick`) and maps its flags onto the
RunConfig fields; `--set section.field=value` reaches any other field (e.g. the ablations:
`--set dymoes.routing=top_k`, `--set limode.frozen_router=true`; a learner's own settings are the
section named after it: `--set er.memories_per_task=500`, `--set tail.rank=16`).
"""
from __future__ import annotations

import argparse
import signal
import sys
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from limode.cli import pipeline, tool_commands


def parser() -> argparse.ArgumentParser:
    from limode.learners import available

    ap = argparse.ArgumentParser(prog="limode", description="LiMoDE: lifelong robot manipulation with a "
                                 "mixture of dynamic experts (pre-training with DyMoES, lifelong learning with LiMoEAM).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    methods = available()  # the registry, so a new learner appears in the help without an edit here
    pipeline.register(sub, methods)
    tool_commands.register(sub, methods)
    ap.set_defaults(commands=sub.choices)
    return ap


def _resume_hint(args) -> str | None:
    """The command that continues the failed run, when its directory was laid out."""
    run_dir = getattr(args, "run_dir", None)
    try:
        laid_out = run_dir is not None and (Path(run_dir) / "run.json").exists()
    except OSError:  # the path itself is what failed (a name too long): no run there to continue
        laid_out = False
    return args.resume_hint if laid_out else None


class Terminated(BaseException):
    """SIGTERM (a scheduler, `kill`, a container stopping) in a command that does work: stopped
    as Ctrl-C stops it, workers and all, with the same message and resume command."""


def _on_sigterm(signum, frame):
    raise Terminated()


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    args.defaults = {a.dest: a.default for a in args.commands[args.cmd]._actions}
    from limode import distributed

    if distributed.launched() and args.cmd != "pretrain":
        print(f"limode {args.cmd}: error: only `limode pretrain` runs data-parallel under torchrun; run "
              f"`limode {args.cmd}` as one process", file=sys.stderr)
        return 2
    # a BaseException, so no `except Exception` on the way mistakes it for a bad file; the server
    # closes its connections on SIGTERM itself
    previous = signal.signal(signal.SIGTERM, _on_sigterm) if args.cmd != "serve" else None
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
    except (KeyboardInterrupt, Terminated) as e:
        hint = _resume_hint(args)
        print(f"limode {args.cmd}: " + ("terminated (SIGTERM)" if isinstance(e, Terminated) else "interrupted")
              + (f"; continue with `{hint}`" if hint else ""), file=sys.stderr)
        return 143 if isinstance(e, Terminated) else 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    return 0


__all__ = ["main", "parser"]
