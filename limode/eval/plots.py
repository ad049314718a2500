"""PNG figures: the success-matrix heatmap of a method."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from limode.utils import atomic_write


def success_heatmap(matrix, tasks, title: str, path: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    K = len(matrix)
    S = np.array([[np.nan if v is None else v for v in row] for row in matrix], dtype=float)
    fig, ax = plt.subplots(figsize=(1.0 + 0.7 * K, 0.8 + 0.6 * K))
    im = ax.imshow(S, vmin=0, vmax=1, cmap="viridis")
    for k in range(K):
        for j in range(k + 1):
            ax.text(j, k, f"{S[k, j]:.2f}", ha="center", va="center", color="w" if S[k, j] < 0.6 else "k", fontsize=8)
    short = [t.removesuffix("-v3") for t in tasks]
    ax.set_xticks(range(K), short, rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(K), [f"after {i + 1}" for i in range(K)], fontsize=8)
    ax.set_xlabel("task evaluated")
    ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=ax, fraction=0.046, label="success rate")
    fig.tight_layout()
    try:
        with atomic_write(path) as tmp:
            fig.savefig(tmp, format="png", dpi=110)
    finally:
        plt.close(fig)
    return Path(path)
