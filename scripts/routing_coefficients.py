"""How a finished run's LiMoDE checkpoints route each lifelong task's own demo windows.

    python scripts/routing_coefficients.py RUN_DIR [--windows 128]

For every seed's final LiMoDE checkpoint (RUN_DIR/limode/seed<s>) and every lifelong task j:
the share of task j's tokens whose own expert j is in the top-k, is the top-1, and the mean
coefficient it carries (mean over the adapted layers, and the smallest layer mean). Windows are
drawn from the task's demonstrations with a fixed seed. (The README's "Measured" section quotes it.)
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from limode.benchmarks import get_benchmark
from limode.checkpoint import load_checkpoint
from limode.config import RunConfig
from limode.data import WindowDataset
from limode.moe import LiMoEAM, banks
from limode.policy.language import task_embeddings
from limode.trainer import prepare_demos


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run_dir")
    ap.add_argument("--windows", type=int, default=128)
    args = ap.parse_args()
    torch.set_num_threads(1)
    run = Path(args.run_dir)
    res = json.loads((run / "results.json").read_text())
    cfg = RunConfig.from_dict(res["config"])
    bench = get_benchmark(cfg.benchmark)
    tasks = list(cfg.lifelong_tasks)
    demos = prepare_demos(cfg, bench, tasks)
    lang = task_embeddings(bench, tasks, cfg.policy.language)
    for seed in cfg.seeds:
        pol, _ = load_checkpoint(run / "limode" / f"seed{seed}")
        pol.eval()
        layers = banks(pol, LiMoEAM)
        cells = []
        for j, task in enumerate(tasks):
            data = WindowDataset([demos[task]], lang[j:j + 1], cfg.policy.history, list(pol.obs_shapes))
            idx = np.random.default_rng(0).permutation(len(data))[: args.windows]
            inputs = {}
            hooks = [b.register_forward_pre_hook(lambda m, a, i=i: inputs.__setitem__(i, a[0].reshape(-1, a[0].shape[-1])))
                     for i, b in enumerate(layers)]
            with torch.no_grad():
                pol(data.batch(idx))
            for h in hooks:
                h.remove()
            with torch.no_grad():
                C = [b.coefficients(inputs[i]) for i, b in enumerate(layers)]  # per layer (tokens, n)
            in_topk = np.mean([float((c[:, j] > 0).float().mean()) for c in C])
            top1 = np.mean([float((c.argmax(-1) == j).float().mean()) for c in C])
            coef = [float(c[:, j].mean()) for c in C]
            cells.append(f"{task}: own in top-k {in_topk:.2f}, top-1 {top1:.2f}, "
                         f"coefficient {np.mean(coef):.2f} (smallest layer {np.min(coef):.2f})")
        print(f"seed {seed}:\n  " + "\n  ".join(cells))


if __name__ == "__main__":
    main()
