"""LIBERO's lifelong metrics (FWT, NBT, AUC), computed as LIBERO's own code does, and three that
read the rest of the matrix.

success_matrix[k][j]: success on task j after learning task k (j <= k; None above the diagonal).
curves[k]: success on task k at each evaluation of its training (epoch 0, eval_every, ...).
With c_k the curve held at its best value from the best evaluation on, and sel_k = max c_k the
success of the checkpoint kept (LIBERO's rule: the first best evaluation):
    FWT   = mean_k mean_e c_k(e)
    NBT_k = mean_{tau > k} (S[k][k] - S[tau][k])        (0 for the last task, still averaged)
    AUC_k = (mean_e c_k(e) + sum_{tau > k} S[tau][k]) / (K - k)
and beyond LIBERO's three:
    final           = mean_j S[K-1][j]                  (the mean final row)
    nbt_selected_k  = mean_{tau > k} (sel_k - S[tau][k]) (NBT against the selected checkpoint:
                      it also counts what a learner's end_task, e.g. LiMoDE's after-task replay,
                      did to the task just learned, which S[k][k] is measured after)
    replay_drop     = max(0, max_k (sel_k - S[k][k]))   (the largest drop of a task's entry below
                      its selected success right after its own task; 0 where end_task changes nothing)
Over seeds a method's metrics are the mean of its seeds' and `metrics_std` their population
standard deviation (numpy's default, ddof 0).
"""
from __future__ import annotations

import numpy as np

METRICS = ("fwt", "nbt", "auc", "final", "nbt_selected", "replay_drop")
# the order and names tables print them in (the report's and merge_results' columns)
COLUMNS = (("fwt", "FWT"), ("nbt", "NBT"), ("nbt_selected", "NBT vs selected"), ("final", "final row"),
           ("auc", "AUC"), ("replay_drop", "replay drop"))


def held_curve(curve) -> np.ndarray:
    c = np.asarray(curve, dtype=float)
    if c.size == 0:
        raise ValueError("empty success curve")
    best = int(c.argmax())  # first best evaluation
    c = c.copy()
    c[best:] = c[best]
    return c


def lifelong_metrics(success_matrix, curves) -> dict[str, float]:
    K = len(success_matrix)
    if K == 0 or len(curves) != K:
        raise ValueError(f"need one curve per task: {K} matrix rows, {len(curves)} curves")
    S = np.full((K, K), np.nan)
    for k, row in enumerate(success_matrix):
        for j in range(k + 1):
            if row[j] is None:
                raise ValueError(f"success_matrix[{k}][{j}] is missing (row k must cover tasks 0..k)")
            S[k, j] = row[j]
    fwt, nbt, nbt_sel, auc, drop = [], [], [], [], []
    for k in range(K):
        c = held_curve(curves[k])
        sel = c[-1]  # the held curve ends at its maximum
        fwt.append(c.mean())
        later = S[k + 1:, k]
        nbt.append(float((S[k, k] - later).mean()) if later.size else 0.0)
        nbt_sel.append(float((sel - later).mean()) if later.size else 0.0)
        auc.append((c.mean() + later.sum()) / (K - k))
        drop.append(sel - S[k, k])
    return {"fwt": float(np.mean(fwt)), "nbt": float(np.mean(nbt)), "auc": float(np.mean(auc)),
            "final": float(S[K - 1].mean()), "nbt_selected": float(np.mean(nbt_sel)),
            "replay_drop": float(max(0.0, max(drop)))}


def seed_metrics(per_seed: list[dict]) -> tuple[list[dict], dict, dict | None]:
    """Each seed's metrics from its success matrix and curves (records written before a metric
    existed gain it), their mean, and their population std (None for one seed)."""
    each = [lifelong_metrics(r["success_matrix"], r["curves"]) for r in per_seed]
    mean = {m: float(np.mean([e[m] for e in each])) for m in METRICS}
    std = {m: float(np.std([e[m] for e in each])) for m in METRICS} if len(each) > 1 else None
    return each, mean, std
