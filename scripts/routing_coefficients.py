"""How a finished run's LiMoDE checkpoints route each lifelong task's own demo windows.

    python scripts/routing_coefficients.py RUN_DIR [--windows 128]

For every seed's final LiMoDE checkpoint (RUN_DIR/limode/seed<s>) and every lifelong task j:
the share of task j's tokens whose own expert j is in the top-k, is the top-1, and the mean
coefficient it carries (mean over the adapted layers, and the smallest layer mean). Windows are
drawn from the task's demonstrations with a fixed seed. (The README's "Measured" section quotes it.)
"""
from __future__ import annotations

import sys

from limode.typed import int_in
from _cli import BadInput, Parser, directory, fail, json_object


def _inputs(run_dir: str):
    """The run's config and its LiMoDE checkpoints, checked before any demo is prepared."""
    run = directory(run_dir, "a finished `limode run` directory")
    path = run / "results.json"
    res = json_object(path, "a finished run's results.json", ("config",))
    if not isinstance(res["config"], dict):
        raise BadInput(f"{path}: 'config' is a JSON {type(res['config']).__name__}, expected the run's config "
                       f"(an object)")
    from limode.config import RunConfig  # after the cheap checks: it loads torch
    from limode.rundir import is_checkpoint

    try:
        cfg = RunConfig.from_dict(res["config"])
    except (TypeError, ValueError, AttributeError) as e:
        raise BadInput(f"{path}: bad 'config' ({e})") from None
    cks = {s: run / "limode" / f"seed{s}" for s in cfg.seeds}
    missing = [str(ck) for ck in cks.values() if not is_checkpoint(ck)]
    if missing:
        raise BadInput(f"no LiMoDE checkpoint (config.json and model.safetensors) in {', '.join(missing)}: the run "
                       f"must have finished `limode` for seeds {list(cfg.seeds)}")
    return cfg, cks


def main(argv: list[str]) -> int:
    ap = Parser(__file__, __doc__)
    ap.add_argument("run_dir", metavar="RUN_DIR", help="a finished run with the limode method")
    ap.add_argument("--windows", type=int_in(1), default=128, help="demo windows per task (default 128)")
    args = ap.parse_args(argv)
    try:
        cfg, cks = _inputs(args.run_dir)
    except BadInput as e:
        return fail(ap.prog, e)
    import numpy as np
    import torch

    from limode.benchmarks import get_benchmark
    from limode.checkpoint import load_checkpoint
    from limode.data import WindowDataset
    from limode.moe import LiMoEAM, banks
    from limode.policy.language import task_embeddings
    from limode.engine.demos import prepare_demos

    torch.set_num_threads(1)
    bench = get_benchmark(cfg.benchmark)
    tasks = list(cfg.lifelong_tasks)
    demos = prepare_demos(cfg, bench, tasks)
    lang = task_embeddings(bench, tasks, cfg.policy.language)
    for seed in cfg.seeds:
        try:
            pol, _ = load_checkpoint(cks[seed])
        except ValueError as e:  # a damaged or diverged checkpoint: named by the loader
            return fail(ap.prog, e)
        pol.eval()
        layers = banks(pol, LiMoEAM)
        if not layers:
            return fail(ap.prog, BadInput(f"{cks[seed]}: no LiMoEAM layers (not a LiMoDE checkpoint)"))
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
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
