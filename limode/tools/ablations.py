"""The paper's stage-2 ablations (Tab. 4a/4b, Tab. 5) on a finished run.

`ablate(run_dir)` re-runs LiMoDE with one switch changed per row, from the run's own pre-trained
checkpoints, seeds, data, budget and evaluation (read from its results.json), and writes
`ablations.json` next to it (`ablations-tasksN.json` for the first N tasks). Rows reach as far
as our switches do:

    default        the run's LiMoDE record (not recomputed when the task set is the run's)
    dense          LiMoEAM on the dense pre-trained backbone instead of DyMoES (Tab. 4a)
    no-replay      no coefficient replay at all (Tab. 4a "+ L_RS" removed)
    lrs-only       L_RS in training only, no after-task replay
    post-only      the after-task replay only, no L_RS in training
    replay-1       one after-task replay epoch instead of 10 (Tab. 5's 10 %, our reading)
    memory-small   256 stored router inputs per layer and task instead of one per training window
    top1, top3     top-k of LiMoEAM (Tab. 5; default 2)
    rank16, rank32 lifelong expert rank (default 8)
    random-init    the new query q_n drawn at random (the paper does not say how it starts)
    frozen-router  router queries not trained (Tab. 4b)

By default the rows of the paper's tables (`PAPER_ROWS`); `REPLAY_ROWS` (Tab. 5's replay rows on
both mechanisms apart), frozen-router and top-any (LiMoEAM routed by the dynamics threshold,
beyond the paper) on request.
With `tasks`, every row (the default one included) runs on the first `tasks` lifelong tasks.
"""
from __future__ import annotations

import copy
import time
from pathlib import Path

from limode.config import apply_set, field_path, RunConfig
from limode.eval.report import aggregate, load_results
from limode.learners.limode import LiMoDEConfig
from limode.engine.pretrain import reusable_pretrain
from limode.engine.run import _job_init, _lifelong_job
from limode.rundir import job_fingerprint
from limode.utils import read_json, worker_pool, write_json_atomic


def _limode(name: str, value) -> str:
    """The `--set` assignment of LiMoDE's field `name`: the field is checked to exist when this
    module is imported (`field_path`), so a renamed field fails loudly, not in a run."""
    return f"{field_path(LiMoDEConfig, name)}={value}"


# row -> (pre-trained backbone, --set assignments)
ROWS: dict[str, tuple[str, tuple[str, ...]]] = {
    "default": ("dymoes", ()),
    "dense": ("dense", ()),
    "no-replay": ("dymoes", (_limode("replay", "false"),)),
    "lrs-only": ("dymoes", (_limode("post_replay_epochs", 0),)),
    "post-only": ("dymoes", (_limode("replay_epochs", 0),)),
    "replay-1": ("dymoes", (_limode("post_replay_epochs", 1),)),
    "memory-small": ("dymoes", (_limode("replay_tokens", 256),)),
    "top1": ("dymoes", (_limode("top_k", 1),)),
    "top3": ("dymoes", (_limode("top_k", 3),)),
    "rank16": ("dymoes", (_limode("rank", 16),)),
    "rank32": ("dymoes", (_limode("rank", 32),)),
    "random-init": ("dymoes", (_limode("query_init", "random"),)),
    "frozen-router": ("dymoes", (_limode("frozen_router", "true"),)),
    "top-any": ("dymoes", (_limode("routing", "top_any"),)),  # beyond the paper: stage-2 dynamics threshold
}
# the rows of the paper's Tab. 4a / 5 that our switches reach (the default of `limode ablate`)
PAPER_ROWS = ("default", "dense", "no-replay", "top1", "rank32", "random-init", "top3", "rank16")
# coefficient replay's two parts apart, the memory size and top-k (`limode ablate --rows replay`)
REPLAY_ROWS = ("default", "no-replay", "lrs-only", "post-only", "replay-1", "memory-small", "top1", "top3")


def ablate(run_dir: Path, rows=None, tasks: int | None = None, jobs: int = 2, progress=print,
           preset: str | None = None) -> dict:
    """`preset`: take the settings from this preset instead of the run's results.json (for a run
    still in progress whose pre-training has finished)."""
    run_dir = Path(run_dir)
    res_path = run_dir / "results.json"
    if preset is not None:
        from limode.config import get_preset

        res, cfg = {"config": get_preset(preset).to_dict(), "methods": {}}, get_preset(preset)
    elif res_path.exists():
        res = load_results(res_path)
        try:
            cfg = RunConfig.from_dict(res["config"])
        except (KeyError, TypeError, ValueError) as e:
            raise ValueError(f"{res_path}: its 'config' is not a RunConfig ({e})") from None
    else:
        raise FileNotFoundError(f"{res_path} not found: run `limode run` first (its checkpoints are reused), "
                                f"or name the run's preset with --preset")
    rows = list(dict.fromkeys(REPLAY_ROWS if rows in (["replay"], ("replay",)) else rows or PAPER_ROWS))
    bad = [r for r in rows if r not in ROWS]
    if bad:
        raise ValueError(f"unknown ablation row(s) {bad}; available: {', '.join(ROWS)}")
    if tasks is not None:
        if not 1 <= tasks <= len(cfg.lifelong_tasks):
            raise ValueError(f"--tasks must be in [1, {len(cfg.lifelong_tasks)}], got {tasks}")
        cfg.lifelong_tasks = cfg.lifelong_tasks[:tasks]
    from limode.benchmarks import get_benchmark

    bench = get_benchmark(cfg.benchmark)
    base_tasks = None  # each checkpoint's own record of its base tasks (a subset of the preset's)
    reuse = tasks in (None, len(res["config"]["lifelong_tasks"])) and "limode" in res["methods"]
    if reuse and "selected" not in res["methods"]["limode"]:
        reuse = False  # a run from before `selected` was recorded: recompute its row too
    roots = [run_dir]
    if (run_dir / "run.json").exists():
        opts = (read_json(run_dir / "run.json").get("options") or {})
        if opts.get("pretrained"):
            roots.append(Path(opts["pretrained"]))
    work = []
    for row in rows:
        if row == "default" and reuse:
            continue
        backbone, sets = ROWS[row]
        c = copy.deepcopy(cfg)
        for a in sets:
            apply_set(c, a)
        for s in cfg.seeds:
            # the run's own pre-training, or the --pretrained directory its run.json names
            ckpt = next(filter(None, (reusable_pretrain(cfg, bench, backbone, s, base_tasks, r) for r in roots)), None)
            if ckpt is None:
                raise FileNotFoundError(f"{' nor '.join(str(Path(r) / 'pretrain' / f'{backbone}-seed{s}') for r in roots)} "
                                        f"not found: row {row!r} needs the run's {backbone} backbone for seed {s} "
                                        f"(add a method that uses it)")
            work.append((row, s, c.to_dict(), str(ckpt)))
    t0 = time.time()
    records: dict[str, list] = {r: [] for r in rows}
    # a shorter --tasks is another experiment: its jobs and table apart from the full sequence's
    tag = "" if tasks in (None, len(res["config"]["lifelong_tasks"])) else f"-tasks{tasks}"
    table = run_dir / f"ablations{tag}.json"
    # the settings every row starts from (a row adds its own --set's): an earlier call's rows are
    # kept beside this call's only when they started from the same
    base = cfg.to_dict()
    base["learners"] = {"limode": base["learners"]["limode"]}  # rows run LiMoDE alone: others' settings do not count
    settings = job_fingerprint(base, "limode", -1, cfg.lifelong_tasks, None)
    out = {"run": str(run_dir), "tasks": list(cfg.lifelong_tasks), "seeds": list(cfg.seeds), "settings": settings,
           "rows": {}, "wall_s": 0.0}
    earlier = read_json(table) if table.exists() else {}
    same = [earlier.get(k) for k in ("tasks", "seeds", "settings")] == [out[k] for k in ("tasks", "seeds", "settings")]
    kept = {r: v for r, v in (earlier.get("rows") or {}).items() if r not in rows} if same else {}
    if earlier.get("rows") and not same:
        progress(f"{table}: its rows were made from other tasks, seeds or settings; replaced by this call's")

    def summarise(row):
        rec = res["methods"]["limode"] if row == "default" and reuse else aggregate(records[row], cfg.seeds)
        return {"sets": list(ROWS[row][1]), "backbone": ROWS[row][0], "metrics": rec["metrics"],
                "metrics_std": rec.get("metrics_std"),
                "per_seed": [{"seed": p["seed"], "metrics": p["metrics"]} for p in rec["per_seed"]]}

    def save():  # after every finished row: an interrupted ablation keeps its finished rows
        # (rows of an earlier call from the same tasks, seeds and settings are kept beside this call's)
        out["rows"] = {**kept, **{r: summarise(r) for r in rows
                                  if (r == "default" and reuse) or len(records[r]) == len(cfg.seeds)}}
        out["pending"] = [r for r in rows if r not in out["rows"]]
        out["wall_s"] = round(time.time() - t0, 1)
        write_json_atomic(table, out)

    out["table"] = str(table)
    with worker_pool(max(1, jobs), _job_init) as pool:
        futs = [(row, s, pool.submit(_lifelong_job, d, "limode", s, ck, str(run_dir / "ablations" / f"{row}{tag}")))
                for row, s, d, ck in work]
        for row, s, f in futs:
            records[row].append(f.result())
            progress(f"ablation {row} seed {s}: {records[row][-1]['metrics']}")
            if len(records[row]) == len(cfg.seeds):
                save()
    save()
    return out


def format_ablations(out: dict) -> str:
    lines = [f"{'row':<14} {'FWT':>11} {'NBT':>11} {'AUC':>11}   per-seed AUC"]
    for row, r in out["rows"].items():
        m, sd = r["metrics"], r["metrics_std"] or {k: 0.0 for k in r["metrics"]}
        cells = " ".join(f"{m[k]:.3f}±{sd[k]:.3f}" for k in ("fwt", "nbt", "auc"))
        lines.append(f"{row:<14} {cells}   " + " / ".join(f"{p['metrics']['auc']:.3f}" for p in r["per_seed"]))
    return "\n".join(lines)


__all__ = ["ROWS", "PAPER_ROWS", "REPLAY_ROWS", "ablate", "format_ablations"]
