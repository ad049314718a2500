"""Merge the method records of several results.json files of one protocol into one file.

    python scripts/merge_results.py OUT.json RESULTS.json[:METHOD=NAME] [RESULTS.json ...]

For methods added to a finished run later (e.g. `limode run --preset evidence --methods ewc
--pretrained RUN_DIR`): the files must share benchmark, preset, seeds and every config section
but the method list and the learners' own sections; each method keeps the provenance (commit) of
the file it came from. `FILE:er=er-random` takes that file's `er` under another name (a variant
run with other learner settings, e.g. `--set er.memory=random`). Prints the table the README
shows, grouped by what a method is told at evaluation (mean ± std over seeds, per-seed AUC,
final row, curve maximum per task, trainable parameters).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


SHARED = ("benchmark", "preset", "seeds")
IGNORED_CONFIG = {"methods", "learners", "jobs"}  # results do not depend on the number of parallel jobs


def _config(res: dict) -> dict:
    """The run's config as the current code reads it (older files migrate), less the method list
    and the learners' own sections."""
    from limode.config import RunConfig

    d = RunConfig.from_dict(res["config"]).to_dict()
    return {k: v for k, v in d.items() if k not in IGNORED_CONFIG}


def _split(arg: str) -> tuple[Path, dict]:
    """FILE or FILE:method=name[,method=name]."""
    path, _, renames = arg.partition(":")
    return Path(path), dict(r.split("=", 1) for r in renames.split(",") if r)


def merge(paths: list) -> dict:
    specs = [_split(str(p)) for p in paths]
    files = [(p, json.loads(Path(p).read_text()), ren) for p, ren in specs]
    first_p, first, _ = files[0]
    base_cfg = _config(first)
    out = {k: first[k] for k in SHARED}
    out.update(methods={}, sources={}, config=first["config"])
    for p, res, renames in files:
        for k in SHARED:
            if res[k] != first[k]:
                raise SystemExit(f"{p}: {k} is {res[k]!r}, {first_p} has {first[k]!r}")
        cfg = _config(res)
        for k in sorted(set(cfg) | set(base_cfg)):
            if cfg.get(k) != base_cfg.get(k):
                raise SystemExit(f"{p}: config section {k!r} differs from {first_p}'s")
        for method, rec in res["methods"].items():
            m = renames.get(method, method)
            if m in out["methods"]:
                raise SystemExit(f"{p}: method {m!r} is already in {out['sources'][m]['file']}")
            out["methods"][m] = rec
            out["sources"][m] = {"file": str(p), "method": method, "provenance": res.get("provenance"),
                                 "wall_s": res.get("wall_s"), "learner_config": _learners(res).get(method)}
    return out


def _learners(res: dict) -> dict:
    from limode.config import RunConfig

    return RunConfig.from_dict(res["config"]).to_dict()["learners"]


def table(res: dict) -> str:
    from limode.eval.report import TOLD_ORDER
    from limode.learners import get_learner

    rows = ["| method | told at evaluation | FWT | NBT (lower is better) | AUC | AUC per seed | final row (mean over seeds) "
            "| curve max per task (mean) | trainable params |", "|---|---|---|---|---|---|---|---|---|"]
    told = {m: get_learner(res.get("sources", {}).get(m, {}).get("method", m)).told for m in res["methods"]}
    for m, rec in sorted(res["methods"].items(), key=lambda kv: TOLD_ORDER.index(told[kv[0]])):
        mt, sd = rec["metrics"], rec.get("metrics_std") or {k: 0.0 for k in rec["metrics"]}
        last = rec["success_matrix"][-1]
        peak = [max(c) for c in rec["curves"]] if len(rec["per_seed"]) == 1 else \
            [sum(max(p["curves"][k]) for p in rec["per_seed"]) / len(rec["per_seed"]) for k in range(len(last))]
        rows.append(f"| {m} | {told[m]} | {mt['fwt']:.3f} ± {sd['fwt']:.3f} | {mt['nbt']:.3f} ± {sd['nbt']:.3f} | "
                    f"{mt['auc']:.3f} ± {sd['auc']:.3f} | "
                    + " / ".join(f"{p['metrics']['auc']:.3f}" for p in rec["per_seed"])
                    + " | " + " / ".join(f"{v:.2f}" for v in last) + " | " + " / ".join(f"{v:.2f}" for v in peak)
                    + f" | {rec['trainable_params']:,} |")
    return "\n".join(rows)


def main(argv: list[str]) -> None:
    if len(argv) < 2:
        raise SystemExit(__doc__)
    out, paths = Path(argv[0]), [Path(p) for p in argv[1:]]
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    from limode.utils import write_json_atomic

    res = merge(paths)
    write_json_atomic(out, res)
    print(table(res))
    print(f"written {out} ({len(res['methods'])} methods, seeds {res['seeds']}; AUC order: "
          + " > ".join(sorted(res["methods"], key=lambda m: -res["methods"][m]["metrics"]["auc"])) + ")")



if __name__ == "__main__":
    main(sys.argv[1:])
