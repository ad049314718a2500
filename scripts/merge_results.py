"""Merge the method records of several results.json files of one protocol into one file.

    python scripts/merge_results.py OUT.json RESULTS.json[:METHOD=NAME] [RESULTS.json ...]

For methods added to a finished run later (e.g. `limode run --preset evidence --methods ewc
--pretrained RUN_DIR`): the files must share benchmark, preset, seeds and every config section
but the method list and the learners' own sections; each method keeps the provenance (commit) of
the file it came from. `FILE:er=er-random` takes that file's `er` under another name (a variant
run with other learner settings, e.g. `--set er.memory=random`). Prints the table the README
shows, grouped by what a method is told at evaluation (mean ± std over seeds, per-seed AUC,
final row, curve maximum per task, trainable parameters).

Files may also hold other seeds of the same method (seeds run as separate runs, `--seeds 1`):
a method's seeds are then pooled (they must not overlap, and its learner settings must agree)
and aggregated as one run of those seeds would be; every method must end with the same seeds.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


SHARED = ("benchmark", "preset")
# results do not depend on the number of parallel jobs; the seeds are checked per method
IGNORED_CONFIG = {"methods", "learners", "jobs", "seeds"}


def _config(res: dict) -> dict:
    """The run's config as the current code reads it (older files migrate), less the method list
    and the learners' own sections."""
    from limode.config import RunConfig

    d = RunConfig.from_dict(res["config"]).to_dict()
    return {k: v for k, v in d.items() if k not in IGNORED_CONFIG}


def _split(arg: str) -> tuple[Path, dict]:
    """FILE or FILE:method=name[,method=name]."""
    path, _, renames = arg.partition(":")
    out = {}
    for r in filter(None, renames.split(",")):
        method, eq, name = r.partition("=")
        if not eq or not method or not name:
            raise ValueError(f"{arg}: a rename is METHOD=NEW_NAME with both names given, got {r!r}")
        out[method] = name
    return Path(path), out


def merge(paths: list) -> dict:
    from limode.eval.report import aggregate, load_results

    specs = [_split(str(p)) for p in paths]
    files = [(p, load_results(p), ren) for p, ren in specs]
    for p, res, ren in files:
        unknown = sorted(set(ren) - set(res["methods"]))
        if unknown:
            raise ValueError(f"{p}: no method {', '.join(unknown)} to rename (it has {', '.join(res['methods'])})")
    first_p, first, _ = files[0]
    base_cfg = _config(first)
    parts: dict[str, list] = {}  # method -> [(file, its name there, results)]
    for p, res, renames in files:
        for k in SHARED:
            if res[k] != first[k]:
                raise ValueError(f"{p}: {k} is {res[k]!r}, {first_p} has {first[k]!r}")
        cfg = _config(res)
        for k in sorted(set(cfg) | set(base_cfg)):
            if cfg.get(k) != base_cfg.get(k):
                raise ValueError(f"{p}: config section {k!r} differs from {first_p}'s")
        for method in res["methods"]:
            parts.setdefault(renames.get(method, method), []).append((p, method, res))
    out = {k: first[k] for k in SHARED}
    out.update(methods={}, sources={}, config=first["config"])
    seeds_of = {}
    for m, got in parts.items():
        seeds = [s for _, _, res in got for s in res["seeds"]]
        if len(set(seeds)) < len(seeds):
            raise ValueError(f"method {m!r}: seed(s) {sorted({s for s in seeds if seeds.count(s) > 1})} in more "
                             f"than one of {[str(p) for p, _, _ in got]}")
        settings = {json.dumps(_learners(res).get(method), sort_keys=True) for _, method, res in got}
        if len({method for _, method, _ in got}) > 1 or len(settings) > 1:
            raise ValueError(f"method {m!r}: another learner or other learner settings in {[str(p) for p, _, _ in got]}")
        if len(got) == 1:
            p, method, res = got[0]
            out["methods"][m] = res["methods"][method]
            seeds_of[m] = [ps.get("seed", s) for ps, s in zip(res["methods"][method]["per_seed"], res["seeds"])]
        else:  # seeds of separate runs: pooled, in seed order, and aggregated as one run's
            rows = sorted(((p_seed.get("seed", s), p_seed, res["methods"][method]) for _, method, res in got
                           for s, p_seed in zip(res["seeds"], res["methods"][method]["per_seed"])),
                          key=lambda t: t[0])
            seeds_of[m] = [s for s, _, _ in rows]
            static = ("tasks", "trainable_params", "total_params", "replay_bytes_per_task")
            for s, _, rec in rows:
                if any(rec[k] != rows[0][2][k] for k in static[:3]):
                    raise ValueError(f"method {m!r}: seed {s} learned other tasks or another model")
            out["methods"][m] = aggregate([{**{k: rec[k] for k in static}, "eval_epochs": rec.get("eval_epochs"), **ps}
                                           for _, ps, rec in rows],
                                          [s for s, _, _ in rows])
        out["sources"][m] = {"file": [str(p) for p, _, _ in got] if len(got) > 1 else str(got[0][0]),
                             "method": got[0][1], "seeds": seeds_of[m],
                             "provenance": [res.get("provenance") for _, _, res in got] if len(got) > 1
                             else got[0][2].get("provenance"),
                             "wall_s": [res.get("wall_s") for _, _, res in got] if len(got) > 1 else got[0][2].get("wall_s"),
                             "learner_config": _learners(got[0][2]).get(got[0][1])}
    if len({tuple(v) for v in seeds_of.values()}) > 1:
        raise ValueError("the methods end with different seeds (or in another order): "
                         + "; ".join(f"{m} {v}" for m, v in seeds_of.items()))
    out["seeds"] = next(iter(seeds_of.values()))
    out["config"] = {**first["config"], "seeds": out["seeds"]}
    return out


def _learners(res: dict) -> dict:
    from limode.config import RunConfig

    return RunConfig.from_dict(res["config"]).to_dict()["learners"]


def table(res: dict) -> str:
    from limode.eval.report import TOLD_ORDER
    from limode.learners import get_learner

    from limode.eval.metrics import COLUMNS

    rows = ["| method | told at evaluation | " + " | ".join(t for _, t in COLUMNS)
            + " | AUC per seed | final row per task (mean over seeds) | curve max per task (mean) | trainable params |",
            "|---" * (len(COLUMNS) + 6) + "|"]
    told = {m: get_learner(res.get("sources", {}).get(m, {}).get("method", m)).told for m in res["methods"]}
    for m, rec in sorted(res["methods"].items(), key=lambda kv: TOLD_ORDER.index(told[kv[0]])):
        mt, sd = rec["metrics"], rec.get("metrics_std") or {k: 0.0 for k in rec["metrics"]}
        last = rec["success_matrix"][-1]
        peak = [max(c) for c in rec["curves"]] if len(rec["per_seed"]) == 1 else \
            [sum(max(p["curves"][k]) for p in rec["per_seed"]) / len(rec["per_seed"]) for k in range(len(last))]
        rows.append(f"| {m} | {told[m]} | "
                    + " | ".join(f"{mt[k]:.3f} ± {sd[k]:.3f}" for k, _ in COLUMNS) + " | "
                    + " / ".join(f"{p['metrics']['auc']:.3f}" for p in rec["per_seed"])
                    + " | " + " / ".join(f"{v:.2f}" for v in last) + " | " + " / ".join(f"{v:.2f}" for v in peak)
                    + f" | {rec['trainable_params']:,} |")
    rows.append("")
    rows.append("± : population std over seeds (ddof 0); metrics as in `limode.eval.metrics`")
    return "\n".join(rows)


def _check_out(out: Path, inputs: list[Path]) -> None:
    """The output is a new file or an earlier merge's output, never an input or a run's own results."""
    if any(out.resolve() == p.resolve() for p in inputs):
        raise ValueError(f"{out} is also an input; give the merged file a path of its own (the first argument)")
    if out.exists():
        try:
            merged_before = "sources" in json.loads(out.read_text())
        except (OSError, ValueError, TypeError):
            merged_before = False
        if not merged_before:
            raise ValueError(f"{out} exists and is not an earlier merge's output (it has no 'sources'): not "
                             f"overwritten. The first argument is the OUTPUT file: "
                             f"merge_results.py OUT.json RESULTS.json [RESULTS.json ...]")


def main(argv: list[str]) -> int:
    from _cli import Parser  # a usage error in one line, as every script's

    ap = Parser(__file__, __doc__)
    ap.add_argument("out", type=Path, help="the merged file to write (new, or an earlier merge's output)")
    ap.add_argument("inputs", nargs="+", metavar="RESULTS.json[:METHOD=NAME]",
                    help="results.json files of runs (or merges) of one protocol")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from limode.utils import write_json_atomic

    try:
        _check_out(args.out, [_split(a)[0] for a in args.inputs])
        res = merge(args.inputs)
    except (ValueError, OSError) as e:  # a bad input: one line, nothing written
        print(f"merge_results.py: error: {e}", file=sys.stderr)
        return 2
    write_json_atomic(args.out, res)
    print(table(res))
    print(f"written {args.out} ({len(res['methods'])} methods, seeds {res['seeds']}; AUC order: "
          + " > ".join(sorted(res["methods"], key=lambda m: -res["methods"][m]["metrics"]["auc"])) + ")")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
