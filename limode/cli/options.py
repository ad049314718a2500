"""What the commands share: value parsers, the options every command that builds a RunConfig
takes, and how those options (and `--resume`) become the RunConfig."""
from __future__ import annotations

import argparse
import dataclasses
import typing
from pathlib import Path

from limode.config import PRESETS, RunConfig, apply_set, get_preset
from limode.sections import DataConfig, EvalConfig, PolicyConfig
from limode.typed import field_doc, int_in, ints_in

# the flags that set one config field each, whatever the command: their help is the field's
# docstring entry (`add_field_flag`), so a setting's meaning is written once, next to the field
FIELD_FLAGS = {
    "--data-dir": (DataConfig, "data_dir"),
    "--obs-mode": (PolicyConfig, "obs_mode"),
    "--episodes": (EvalConfig, "episodes"),
    "--workers": (EvalConfig, "workers"),
    "--threads": (RunConfig, "threads"),
    "--jobs": (RunConfig, "jobs"),
    "--seeds": (RunConfig, "seeds"),
    "--methods": (RunConfig, "methods"),
    "--action-noise": (DataConfig, "action_noise"),
    "--device": (RunConfig, "device"),
}


def csv(s: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in s.split(",") if x.strip())


def ints(s: str) -> tuple[int, ...]:
    """--seeds: comma-separated integers; `0,,1` or a stray comma is an error (a seed left out by
    mistake, not silently dropped)."""
    try:
        return ints_in(-2**63)(s)
    except argparse.ArgumentTypeError:
        raise ValueError(f"--seeds: expected comma-separated integers, got {s!r}") from None


def add_field_flag(p: argparse.ArgumentParser, flag: str, extra: str = "", **kw) -> argparse.Action:
    """Add `flag` (one of FIELD_FLAGS) with its field's docstring entry as its help (`extra`
    appended, e.g. the registered method names); the action records its field in `config_field`."""
    cls, name = FIELD_FLAGS[flag]
    action = p.add_argument(flag, help=(field_doc(cls, name) + extra).replace("%", "%%"), **kw)
    action.config_field = (cls, name)
    return action


def add_config_flags(p: argparse.ArgumentParser, cls) -> None:
    """One flag per field of the dataclass `cls`, whose fields carry their help and integer range
    in `metadata` (e.g. `limode.serve.ServeConfig`): the config stays the one home of each default."""
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        low, high = f.metadata.get("range", (None, None))
        kind = {int: int_in(low if low is not None else -2**63, high), float: float}.get(hints[f.name], str)
        default = f" (default {f.default})" if f.default is not None else ""
        p.add_argument(f"--{f.name.replace('_', '-')}", type=kind, default=f.default, help=f.metadata["help"] + default)


def config_from_flags(args, cls, **given):
    """The dataclass `cls` from the flags `add_config_flags` made (values in `given` win)."""
    return cls(**{f.name: given.get(f.name, getattr(args, f.name)) for f in dataclasses.fields(cls)})


def add_common(p: argparse.ArgumentParser, eval_episodes: bool = True) -> None:
    """The flags of every command that builds a RunConfig: a preset, then fields of it (default:
    the preset's); `eval_episodes=False` for `limode demos`, which evaluates nothing."""
    p.epilog = "A setting not given takes the preset's value; --set reaches every other field."
    p.add_argument("--preset", choices=sorted(PRESETS), help="named configuration to start from (default: quick)")
    add_field_flag(p, "--data-dir")
    add_field_flag(p, "--obs-mode", choices=("state", "image"))
    if eval_episodes:
        add_field_flag(p, "--episodes", type=int)
    add_field_flag(p, "--workers", type=int)
    add_field_flag(p, "--threads", type=int)
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE",
                   help="override any config field, e.g. dymoes.routing=top_k, lifelong.epochs=4")


def build_config(args) -> RunConfig:
    cfg = get_preset(args.preset or "quick")
    if getattr(args, "data_dir", None):
        cfg.data.data_dir = args.data_dir
    if getattr(args, "obs_mode", None):
        cfg.policy.obs_mode = args.obs_mode
    if getattr(args, "episodes", None) is not None:  # `limode demos` has none (--demos-per-task is its own)
        cfg.eval.episodes = args.episodes
    if getattr(args, "workers", None) is not None:
        cfg.eval.workers = args.workers
    if getattr(args, "threads", None) is not None:
        cfg.threads = args.threads
    if getattr(args, "jobs", None) is not None:
        cfg.jobs = args.jobs
    if getattr(args, "device", None):
        cfg.device = args.device
    if getattr(args, "methods", None):
        cfg.methods = csv(args.methods)
    if getattr(args, "seeds", None):
        cfg.seeds = ints(args.seeds)
    for s in getattr(args, "set", []):
        apply_set(cfg, s)
    cfg.__post_init__()
    return cfg


_SETTINGS = ("preset", "data_dir", "obs_mode", "episodes", "workers", "threads", "jobs", "device", "methods", "seeds",
             "set", "pretrained", "tasks", "checkpoint", "method", "seed", "out")


def resumed(args) -> tuple[RunConfig, dict]:
    """--resume DIR: the config and options the run in DIR started with; no other setting may be given."""
    from limode.rundir import resumed_config

    given = [f"--{k.replace('_', '-')}" for k in _SETTINGS
             if getattr(args, k, None) not in (None, [], args.defaults.get(k))]
    if given:
        raise ValueError(f"--resume takes every setting from {Path(args.resume) / 'run.json'}; drop {', '.join(given)}")
    return resumed_config(Path(args.resume), args.cmd)
