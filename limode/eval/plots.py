"""PNG figures of a run: success matrices, learning curves, metric and cost bars (matplotlib, Agg)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from limode.utils import atomic_write


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    plt = _plt()
    try:
        fig.tight_layout()
        with atomic_write(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
    return Path(path)


def _short(task: str) -> str:
    return task.removesuffix("-v3") if len(task) < 30 else task[:27] + "..."


def success_heatmap(matrix, tasks, title: str, path: Path) -> Path:
    plt = _plt()
    K = len(matrix)
    S = np.array([[np.nan if v is None else v for v in row] for row in matrix], dtype=float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.7 * K, 0.8 + 0.6 * K))
    im = ax.imshow(S, vmin=0, vmax=1, cmap="viridis")
    for k in range(K):
        for j in range(k + 1):
            ax.text(j, k, f"{S[k, j]:.2f}", ha="center", va="center", color="w" if S[k, j] < 0.6 else "k", fontsize=8)
    short = [_short(t) for t in tasks]
    ax.set_xticks(range(K), short, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(K), [f"after {i + 1}" for i in range(K)], fontsize=8)
    ax.set_xlabel("task evaluated")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, label="success rate")
    return _save(fig, path)


def learning_curves(curves, selected, tasks, epochs: list[int], title: str, path: Path) -> Path:
    """Success on each task while it trains (one panel per task), the selected checkpoint marked."""
    plt = _plt()
    K = len(curves)
    cols = min(K, 5)
    rows = (K + cols - 1) // cols
    fig, axes = plt.subplots(rows, cols, figsize=(2.4 * cols, 2.0 * rows), squeeze=False, sharey=True)
    for k, ax in enumerate(axes.flat):
        if k >= K:
            ax.axis("off")
            continue
        c = np.asarray(curves[k], dtype=float)
        x = epochs[:len(c)] if len(epochs) >= len(c) else list(range(len(c)))
        ax.plot(x, c, "o-", ms=3)
        best = int(np.flatnonzero(c == c.max())[0])  # the earliest checkpoint on ties, as the trainer keeps
        ax.plot([x[best]], [selected[k]], "r*", ms=10, label="selected")
        ax.set_ylim(-0.05, 1.05)
        ax.set_title(_short(tasks[k]), fontsize=8)
        ax.set_xlabel("epoch", fontsize=7)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel("success", fontsize=8)
    fig.suptitle(title, fontsize=9)
    return _save(fig, path)


def metric_bars(rows: list[tuple[str, dict, dict | None]], path: Path) -> Path:
    """FWT / NBT / AUC per (run, method): rows of (label, metrics, stds or None)."""
    plt = _plt()
    keys = ("fwt", "nbt", "auc")
    fig, ax = plt.subplots(figsize=(max(4.0, 0.9 * len(rows) + 2), 3.0))
    w = 0.8 / len(keys)
    x = np.arange(len(rows))
    for i, key in enumerate(keys):
        vals = [r[1][key] for r in rows]
        err = [(r[2] or {}).get(key, 0.0) for r in rows]
        ax.bar(x + (i - 1) * w, vals, w, yerr=err, capsize=2, label=key.upper())
    ax.set_xticks(x, [r[0] for r in rows], rotation=30, ha="right", fontsize=8)
    ax.set_ylim(0, 1)
    ax.legend(fontsize=8)
    ax.set_title("lifelong metrics (mean ± std over seeds; NBT: lower is better)", fontsize=9)
    return _save(fig, path)


def cost_bars(rows: list[tuple[str, int, float]], path: Path) -> Path:
    """Trainable parameters and replay memory per task per (run, method): rows of (label, params, MB)."""
    plt = _plt()
    fig, (a, b) = plt.subplots(1, 2, figsize=(max(6.0, 1.2 * len(rows) + 3), 3.0))
    labels = [r[0] for r in rows]
    a.bar(labels, [r[1] for r in rows])
    a.set_title("trainable parameters (lifelong stage)", fontsize=9)
    b.bar(labels, [r[2] for r in rows], color="tab:orange")
    b.set_title("replay memory per task (MB)", fontsize=9)
    for ax in (a, b):
        ax.tick_params(axis="x", labelrotation=30, labelsize=8)
    return _save(fig, path)
