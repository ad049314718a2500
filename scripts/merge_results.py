"""Merge the method records of several results.json files of one protocol into one file.

    python scripts/merge_results.py OUT.json RESULTS.json [RESULTS.json ...]

For methods added to a finished run later (e.g. `limode run --preset evidence --methods ewc
--pretrained RUN_DIR`): the files must share benchmark, preset, seeds and every config section
but the method list and the learners' own sections; each method keeps the provenance (commit) of
the file it came from. Prints the table the README shows (mean ± std over seeds, per-seed AUC,
final row, trainable parameters).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path


SHARED = ("benchmark", "preset", "seeds")
IGNORED_CONFIG = {"methods", "learners"}


def _config(res: dict) -> dict:
    """The run's config as the current code reads it (older files migrate), less the method list
    and the learners' own sections."""
    from limode.config import RunConfig

    d = RunConfig.from_dict(res["config"]).to_dict()
    return {k: v for k, v in d.items() if k not in IGNORED_CONFIG}


def merge(paths: list[Path]) -> dict:
    files = [(p, json.loads(Path(p).read_text())) for p in paths]
    first_p, first = files[0]
    base_cfg = _config(first)
    out = {k: first[k] for k in SHARED}
    out.update(methods={}, sources={}, config=first["config"])
    for p, res in files:
        for k in SHARED:
            if res[k] != first[k]:
                raise SystemExit(f"{p}: {k} is {res[k]!r}, {first_p} has {first[k]!r}")
        cfg = _config(res)
        for k in sorted(set(cfg) | set(base_cfg)):
            if cfg.get(k) != base_cfg.get(k):
                raise SystemExit(f"{p}: config section {k!r} differs from {first_p}'s")
        for m, rec in res["methods"].items():
            if m in out["methods"]:
                raise SystemExit(f"{p}: method {m!r} is already in {out['sources'][m]['file']}")
            out["methods"][m] = rec
            out["sources"][m] = {"file": str(p), "provenance": res.get("provenance"), "wall_s": res.get("wall_s"),
                                 "learner_config": _learners(res).get(m)}
    return out


def _learners(res: dict) -> dict:
    from limode.config import RunConfig

    return RunConfig.from_dict(res["config"]).to_dict()["learners"]


def table(res: dict) -> str:
    rows = ["| method | FWT | NBT (lower is better) | AUC | AUC per seed | final row (mean over seeds) | trainable params |",
            "|---|---|---|---|---|---|---|"]
    for m, rec in res["methods"].items():
        mt, sd = rec["metrics"], rec.get("metrics_std") or {k: 0.0 for k in rec["metrics"]}
        last = rec["success_matrix"][-1]
        rows.append(f"| {m} | {mt['fwt']:.3f} ± {sd['fwt']:.3f} | {mt['nbt']:.3f} ± {sd['nbt']:.3f} | "
                    f"{mt['auc']:.3f} ± {sd['auc']:.3f} | "
                    + " / ".join(f"{p['metrics']['auc']:.3f}" for p in rec["per_seed"])
                    + " | " + " / ".join(f"{v:.2f}" for v in last) + f" | {rec['trainable_params']:,} |")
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
