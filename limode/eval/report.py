"""Results of finished jobs as records and tables: seeds aggregated, the metric table printed."""
from __future__ import annotations

import numpy as np

from limode.eval.metrics import METRICS, seed_metrics
from limode.rundir import read_results


def load_results(path) -> dict:
    """A run's results.json, checked (`limode.rundir.read_results`), with every metric of
    `limode.eval.metrics`: a file written before a metric existed gets it from its seeds' records."""
    res = read_results(path)
    for rec in res["methods"].values():
        if not set(METRICS) <= set(rec["metrics"]):
            each, rec["metrics"], std = seed_metrics(rec["per_seed"])
            for r, e in zip(rec["per_seed"], each):
                r["metrics"] = e
            if std is not None:
                rec["metrics_std"] = std
    return res


def aggregate(per_seed: list[dict], seeds) -> dict:
    """One method's record: seed 0's layout when one seed, means (and stds) over seeds otherwise."""
    first = per_seed[0]
    rec = {k: first[k] for k in ("tasks", "trainable_params", "total_params", "replay_bytes_per_task")}
    each, rec["metrics"], std = seed_metrics(per_seed)
    per_seed = [{**r, "metrics": m} for r, m in zip(per_seed, each)]
    if len(per_seed) == 1:
        rec.update(success_matrix=first["success_matrix"], curves=first["curves"], selected=first["selected"])
    else:
        K = len(first["tasks"])
        rec["success_matrix"] = [[float(np.mean([r["success_matrix"][k][j] for r in per_seed])) if j <= k else None
                                  for j in range(K)] for k in range(K)]
        rec["curves"] = [np.mean([r["curves"][k] for r in per_seed], axis=0).tolist() for k in range(K)]
        rec["selected"] = np.mean([r["selected"] for r in per_seed], axis=0).tolist()
        rec["metrics_std"] = std
    # per seed, per task: the index in its curve of the checkpoint kept (the first maximum)
    rec["selected_epoch"] = [r.get("selected_epoch") for r in per_seed]
    rec["eval_epochs"] = first.get("eval_epochs")
    rec["per_seed"] = [dict(seed=s, **{k: r.get(k) for k in ("success_matrix", "curves", "selected", "selected_epoch",
                                                       "router_drift", "probes",
                                                       "metrics", "wall_s", "train_s", "eval_s")},
                            **({"fit": r["fit"]} if r.get("fit") else {}))  # data.heldout_demos > 0
                       for s, r in zip(seeds, per_seed)]
    return rec


def format_table(results: dict) -> str:
    """Method x metrics (mean ± population std over seeds when several; `limode.eval.metrics`):
    FWT, NBT, NBT against the selected checkpoint, the mean final row, AUC, and the largest drop of a
    task's entry below its selected success right after its own task (what the learner's end_task
    did; 0 when it changes nothing); then the per-seed AUCs."""
    from limode.learners import available, get_learner

    cols = (("fwt", "FWT"), ("nbt", "NBT"), ("nbt_selected", "NBT@sel"), ("final", "final"), ("auc", "AUC"),
            ("replay_drop", "drop"))
    rows = [f"{'method':<10} " + " ".join(f"{t:>11}" for _, t in cols)
            + f" {'trainable':>10} {'replay/task':>12}  per-seed AUC"]
    told = {m: get_learner(m).told if m in available() else "?" for m in results["methods"]}
    order = [t for t in TOLD_ORDER if t in told.values()] + sorted(set(told.values()) - set(TOLD_ORDER))
    group = None
    for m, rec in sorted(results["methods"].items(), key=lambda kv: order.index(told[kv[0]])):
        if len(order) > 1 and told[m] != group:
            group = told[m]
            rows.append(f"-- told at evaluation: {group}")
        mt, sd = rec["metrics"], rec.get("metrics_std")
        fmt = (lambda k: f"{mt[k]:.3f}") if sd is None else (lambda k: f"{mt[k]:.3f}±{sd[k]:.3f}")
        rb = rec["replay_bytes_per_task"]
        replay = f"{np.mean(rb) / 2**20:.2f} MB" if rb else "-"
        seeds = " / ".join(f"{r['metrics']['auc']:.3f}" for r in rec["per_seed"])
        rows.append(f"{m:<10} " + " ".join(f"{fmt(k):>11}" for k, _ in cols)
                    + f" {rec['trainable_params']:>10,} {replay:>12}  {seeds}")
    if len(results.get("seeds") or ()) > 1:
        rows.append("± : population std over seeds (ddof 0)")
    return "\n".join(rows)


def format_fit(results: dict) -> str:
    """The fit of each method (runs with data.heldout_demos > 0), so that learning less can be told
    apart as underfitting or as the same loss and worse rollouts: per task, the BC negative
    log-likelihood (lower is better) on the task's training windows and on its held-out demos at
    the selected checkpoint, beside the selected success; means over the seeds that have it.
    Empty when no method measured it."""
    rows = []
    for m, rec in results["methods"].items():
        seeds = [r for r in rec["per_seed"] if r.get("fit")]
        if not seeds:
            continue
        w = max(22, *(len(t) for t in rec["tasks"]))
        if not rows:
            rows = ["fit (BC NLL at the selected checkpoint; mean over seeds)",
                    f"{'method':<12} {'task':<{w}} {'train':>8} {'held-out':>9} {'gap':>7} {'selected':>9}"]
        for k, task in enumerate(rec["tasks"]):
            tr = float(np.mean([r["fit"][k]["train_nll_selected"] for r in seeds]))
            ho = float(np.mean([r["fit"][k]["heldout_nll_selected"] for r in seeds]))
            sel = float(np.mean([r["selected"][k] for r in seeds]))
            rows.append(f"{m:<12} {task:<{w}} {tr:>8.3f} {ho:>9.3f} {ho - tr:>7.3f} {sel:>9.2f}")
        tr = np.mean([f["train_nll_selected"] for r in seeds for f in r["fit"]])
        ho = np.mean([f["heldout_nll_selected"] for r in seeds for f in r["fit"]])
        sel = np.mean([x for r in seeds for x in r["selected"]])
        rows.append(f"{m:<12} {'(all tasks)':<{w}} {tr:>8.3f} {ho:>9.3f} {ho - tr:>7.3f} {sel:>9.2f}"
                    f"  ({len(seeds)} seed{'s' if len(seeds) > 1 else ''})")
    return "\n".join(rows)


# the groups of the metric table, by what a method is told at evaluation (Learner.told)
TOLD_ORDER = ("nothing", "instruction lookup", "task id", "all data")
