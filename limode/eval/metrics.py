"""LIBERO's lifelong metrics (FWT, NBT, AUC), computed as LIBERO's own code does.

success_matrix[k][j]: success on task j after learning task k (j <= k; None above the diagonal).
curves[k]: success on task k at each evaluation of its training (epoch 0, eval_every, ...).
With c_k the curve held at its best value from the best evaluation on:
    FWT   = mean_k mean_e c_k(e)
    NBT_k = mean_{tau > k} (S[k][k] - S[tau][k])        (0 for the last task, still averaged)
    AUC_k = (mean_e c_k(e) + sum_{tau > k} S[tau][k]) / (K - k)
"""
from __future__ import annotations

import numpy as np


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
    fwt, nbt, auc = [], [], []
    for k in range(K):
        c = held_curve(curves[k])
        fwt.append(c.mean())
        later = S[k + 1:, k]
        nbt.append(float((S[k, k] - later).mean()) if later.size else 0.0)
        auc.append((c.mean() + later.sum()) / (K - k))
    return {"fwt": float(np.mean(fwt)), "nbt": float(np.mean(nbt)), "auc": float(np.mean(auc))}
