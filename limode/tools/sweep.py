"""`limode sweep`: a grid of config changes x seeds, one run directory per cell, cells in parallel on Ray.

A grid is a list of `section.field=v1,v2,...` axes (their product is the set of cells), given with
`--grid` or by name (`GRIDS`: the paper's ablation and sensitivity tables). Every cell is a whole
`limode run` of the preset with that cell's assignments, all seeds, in OUT/<cell>/; a finished
cell is skipped on a rerun and an unfinished one resumes (limode.rundir). Cells run as Ray tasks,
one CPU each: a local Ray instance by default, `--address` for an existing cluster (the run
directories must then be on storage every node sees). The sweep writes OUT/sweep.json (one row per
cell and method: mean ± std over seeds) and OUT/report/report.html over every cell.
"""
from __future__ import annotations

import itertools
import json
import time
from pathlib import Path

# the paper's tables as grids (Tab. 4a DyMoES rows, Tab. 4b / Tab. 5 LiMoEAM rows and sensitivity),
# and "limoeam-routing": stage-2 routing with the dynamics threshold (beyond the paper)
GRIDS: dict[str, list[str]] = {
    "tab4a-routing": ["dymoes.routing=top_any,top_k,gumbel"],
    "tab4a-threshold": ["dymoes.threshold=dynamics,shared"],
    "tab4a-ranks": ["dymoes.ranks=[4,8,16,32],[8,8,8,8],[16,16,16,16]"],
    "tab4b-router": ["limode.frozen_router=false,true"],
    "tab5-topk": ["limode.top_k=1,2,3"],
    "tab5-rank": ["limode.rank=8,16,32"],
    "tab5-replay": ["limode.post_replay_epochs=0,1,10"],
    "tab5-history": ["policy.history=5,10,15"],
    "limoeam-routing": ["limode.routing=top_k,top_any"],
}

# tables of one change at a time: the preset's own settings, then each assignment alone (the
# paper's Tab. 5(b) DyMoES rows; the Shared MoE row is dymoes.token_wise=false)
ONE_AT_A_TIME: dict[str, list[str]] = {
    "dymoes-choices": ["dymoes.routing=top_k", "dymoes.routing=gumbel", "dymoes.threshold=shared",
                       "dymoes.ranks=[8,8,8,8]", "dymoes.token_wise=false", "dymoes.rdr_weight=0"],
}


def _split_values(raw: str) -> list[str]:
    """`a,b,c` -> values; commas inside [...] stay (list-valued fields: `[8,8],[4,4]`)."""
    out, depth, cur = [], 0, ""
    for ch in raw:
        if ch == "," and depth == 0:
            out.append(cur)
            cur = ""
            continue
        depth += ch == "["
        depth -= ch == "]"
        cur += ch
    out.append(cur)
    return [v.strip() for v in out if v.strip()]


def resolve_axes(grid: list[str], tables: tuple[str, ...] = ()) -> list[str]:
    """The axes of a sweep: `grid` (SECTION.FIELD=V1,V2 each) and the axes of the named `tables`
    (grids; a one-at-a-time table adds no axis, see `resolve_cells`)."""
    axes = list(grid)
    for name in tables:
        if name not in GRIDS and name not in ONE_AT_A_TIME:
            raise ValueError(f"--table {name}: unknown; available: {', '.join([*GRIDS, *ONE_AT_A_TIME])}")
        axes += GRIDS.get(name, [])
    if not axes and not any(n in ONE_AT_A_TIME for n in tables):
        raise ValueError("nothing to sweep: give --grid section.field=v1,v2 or --table NAME")
    return axes


def resolve_cells(grid: list[str], tables: tuple[str, ...] = ()) -> list[list[str]]:
    """The cells of a sweep: the product of its axes (`resolve_axes`), each crossed with the
    one-at-a-time tables' rows (the preset's settings, then each of the table's changes alone)."""
    axes = resolve_axes(grid, tables)
    cells = parse_grid(axes) if axes else [[]]
    for name in tables:
        if name in ONE_AT_A_TIME:
            rows = [[]] + [[a] for a in ONE_AT_A_TIME[name]]
            parse_grid([a for a in ONE_AT_A_TIME[name]])  # each row checked as an assignment
            cells = [c + r for c in cells for r in rows]
    return cells


def parse_grid(axes: list[str]) -> list[list[str]]:
    """Axes `section.field=v1,v2` -> the cells: lists of `section.field=v` assignments."""
    parsed = []
    for axis in axes:
        if "=" not in axis:
            raise ValueError(f"--grid expects section.field=v1,v2,..., got {axis!r}")
        key, raw = axis.split("=", 1)
        values = _split_values(raw)
        if not values:
            raise ValueError(f"--grid {axis}: no values")
        parsed.append([f"{key}={v}" for v in values])
    return [list(c) for c in itertools.product(*parsed)]


def cell_name(cell: list[str]) -> str:
    keep = "".join(ch if ch.isalnum() or ch in "._=-" else "_" for ch in "+".join(cell))
    return keep or "default"


def cell_config(preset: str, cell: list[str], seeds, methods, common=()):
    from limode.config import apply_set, get_preset

    cfg = get_preset(preset)
    if seeds:
        cfg.seeds = tuple(seeds)
    if methods:
        cfg.methods = tuple(methods)
    for a in list(common) + cell:
        apply_set(cfg, a)
    cfg.jobs, cfg.threads, cfg.eval.workers = 1, 1, 1  # one Ray CPU per cell
    cfg.__post_init__()
    return cfg


def _run_cell(cfg_dict: dict, out: str) -> dict:
    import warnings

    import torch

    from limode.config import RunConfig
    from limode.engine.progress import BARS
    from limode.engine.run import run

    warnings.filterwarnings("ignore")
    BARS["disable"] = True
    torch.set_num_threads(1)
    out_p = Path(out)
    return run(RunConfig.from_dict(cfg_dict), out_p, resume=(out_p / "run.json").exists())


def sweep(preset: str, axes: list[str], out: Path, seeds=None, methods=None, address: str | None = None,
          num_cpus: int | None = None, progress=print, common=(), cells: list[list[str]] | None = None) -> dict:
    """Run every cell of the grid `axes` (or the given `cells`, lists of assignments; with the
    assignments `common` applied to all) into out/<cell>/."""
    import ray

    from limode.eval.html import write_report
    from limode.eval.report import load_results
    from limode.rundir import read_run
    from limode.utils import write_json_atomic

    out = Path(out).resolve()  # Ray workers (on other nodes too) get an absolute path
    cells = parse_grid(axes) if cells is None else cells
    cfgs = {cell_name(c): (c, cell_config(preset, c, seeds, methods, common)) for c in cells}  # all checked before work
    if len(cfgs) < len(cells):
        raise ValueError(f"two cells of the grid map to one directory name: {[cell_name(c) for c in cells]}")
    for n, (_, cfg) in cfgs.items():  # a cell directory from an earlier sweep must hold this cell's run
        if (out / n / "run.json").exists():
            stored, _ = read_run(out / n, "run")
            if json.loads(json.dumps(cfg.to_dict())) != stored:
                raise ValueError(f"{out / n}: holds a run with other settings than this sweep's cell {n} (seeds, "
                                 f"methods, --set or preset changed); use another --out")
    todo = {n: v for n, v in cfgs.items() if not (out / n / "results.json").exists()}
    if todo:  # demos recorded once, here, rather than by cells racing for the same files
        from limode.benchmarks import get_benchmark
        from limode.engine.demos import prepare_demos

        for _, cfg in todo.values():
            bench = get_benchmark(cfg.benchmark)
            prepare_demos(cfg, bench, cfg.base_tasks, strict=False)
            prepare_demos(cfg, bench, cfg.lifelong_tasks, lifelong=True)
    for n in cfgs:
        if n not in todo:
            progress(f"cell {n}: finished, skipped")
    t0 = time.time()
    if todo:
        started = not ray.is_initialized()
        if started:
            ray.init(address=address, num_cpus=None if address else (num_cpus or 2), include_dashboard=False,
                     log_to_driver=False, configure_logging=False)
        try:
            remote = ray.remote(num_cpus=1)(_run_cell)
            refs = {remote.remote(cfg.to_dict(), str(out / n)): n for n, (_, cfg) in todo.items()}
            pending = list(refs)
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                ray.get(ready[0])  # a failed cell raises here, naming its error
                progress(f"cell {refs[ready[0]]}: done")
        finally:
            if started:
                ray.shutdown()
    rows = []
    for n, (cell, cfg) in cfgs.items():
        res = load_results(out / n / "results.json")
        for m, rec in res["methods"].items():
            rows.append({"cell": n, "sets": cell, "method": m, "metrics": rec["metrics"],
                         "metrics_std": rec.get("metrics_std"),
                         "per_seed_auc": [p["metrics"]["auc"] for p in rec["per_seed"]]})
    result = {"preset": preset, "grid": axes, "seeds": list(cfgs[next(iter(cfgs))][1].seeds), "rows": rows,
              "wall_s": round(time.time() - t0, 1)}
    write_json_atomic(out / "sweep.json", result)
    write_report([out / n for n in cfgs], out / "report")
    return result


def format_sweep(result: dict) -> str:
    lines = [f"{'cell':<34} {'method':<9} {'FWT':>13} {'NBT':>13} {'AUC':>13}   per-seed AUC"]
    for r in result["rows"]:
        m, sd = r["metrics"], r["metrics_std"] or {k: 0.0 for k in r["metrics"]}
        cells = " ".join(f"{m[k]:.3f} ± {sd[k]:.3f}" for k in ("fwt", "nbt", "auc"))
        lines.append(f"{r['cell']:<34} {r['method']:<9} {cells}   " + " / ".join(f"{a:.3f}" for a in r["per_seed_auc"]))
    return "\n".join(lines)
