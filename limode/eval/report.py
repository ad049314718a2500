"""Results of finished jobs as records and tables: seeds aggregated, the metric table printed."""
from __future__ import annotations

import numpy as np


def aggregate(per_seed: list[dict], seeds) -> dict:
    """One method's record: seed 0's layout when one seed, means (and stds) over seeds otherwise."""
    first = per_seed[0]
    rec = {k: first[k] for k in ("tasks", "trainable_params", "total_params", "replay_bytes_per_task")}
    if len(per_seed) == 1:
        rec.update(success_matrix=first["success_matrix"], curves=first["curves"], selected=first["selected"],
                   metrics=first["metrics"])
    else:
        K = len(first["tasks"])
        rec["success_matrix"] = [[float(np.mean([r["success_matrix"][k][j] for r in per_seed])) if j <= k else None
                                  for j in range(K)] for k in range(K)]
        rec["curves"] = [np.mean([r["curves"][k] for r in per_seed], axis=0).tolist() for k in range(K)]
        rec["selected"] = np.mean([r["selected"] for r in per_seed], axis=0).tolist()
        rec["metrics"] = {m: float(np.mean([r["metrics"][m] for r in per_seed])) for m in ("fwt", "nbt", "auc")}
        rec["metrics_std"] = {m: float(np.std([r["metrics"][m] for r in per_seed])) for m in ("fwt", "nbt", "auc")}
    # per seed, per task: the index in its curve of the checkpoint kept (the first maximum)
    rec["selected_epoch"] = [r.get("selected_epoch") for r in per_seed]
    rec["eval_epochs"] = first.get("eval_epochs")
    rec["per_seed"] = [dict(seed=s, **{k: r.get(k) for k in ("success_matrix", "curves", "selected", "selected_epoch",
                                                       "router_drift", "probes",
                                                       "metrics", "wall_s", "train_s", "eval_s")})
                       for s, r in zip(seeds, per_seed)]
    return rec


def format_table(results: dict) -> str:
    """Method x FWT / NBT / AUC (mean ± std over seeds when several), the per-seed AUCs, and the
    largest drop from a task's selected checkpoint to its entry in the row after it (what the
    learner's end_task did; 0 when it changes nothing)."""
    from limode.learners import available, get_learner

    rows = [f"{'method':<10} {'FWT':>11} {'NBT':>11} {'AUC':>11} {'trainable':>10} {'replay/task':>12} "
            f"{'max drop':>8}  per-seed AUC"]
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
        drops = [sel - r["success_matrix"][k][k] for r in rec["per_seed"] for k, sel in enumerate(r.get("selected") or [])]
        drop = f"{max(drops):.2f}" if drops else "-"
        seeds = " / ".join(f"{r['metrics']['auc']:.3f}" for r in rec["per_seed"])
        rows.append(f"{m:<10} {fmt('fwt'):>11} {fmt('nbt'):>11} {fmt('auc'):>11} {rec['trainable_params']:>10,} "
                    f"{replay:>12} {drop:>8}  {seeds}")
    return "\n".join(rows)


# the groups of the metric table, by what a method is told at evaluation (Learner.told)
TOLD_ORDER = ("nothing", "instruction lookup", "task id", "all data")
