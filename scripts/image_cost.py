"""What one training step and one evaluation episode cost in the image regime, against the state
regime measured in the same run (ratios printed), on this machine.

    python scripts/image_cost.py [--sizes 32,48,64] [--threads 1] [--rounds 5] [--json FILE]

Rows (batch 32, history T = 10, the `evidence` policy: embed 64, 4 layers; AdamW):
  state            forward + backward + AdamW on object-state windows (the state regime)
  image S          the same with the corner camera at S x S px, the conv encoder training (stage 1)
  image S cached   the conv tower frozen and its per-frame features precomputed (stage 2 with
                   `policy.frozen_vision`): only the projection, transformer and head train
  env S            one Meta-World step with the corner camera rendered at S x S px (fast render),
                   against one state step
Medians over interleaved rounds; a ratio is taken in each round against the state row of that round.
"""
from __future__ import annotations

import statistics
import sys
import time

from _cli import BadInput, Parser, fail, output_file


def _time(fn, n: int) -> float:
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def main(argv=None) -> int:
    ap = Parser(__file__, __doc__)
    ap.add_argument("--sizes", default="32,48,64", help="image sides to time (comma-separated)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (default 1, as a job of a run)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (medians reported)")
    ap.add_argument("--steps", type=int, default=5, help="timed training steps per row and round")
    ap.add_argument("--env-steps", type=int, default=100, help="timed env steps per row and round")
    ap.add_argument("--no-env", action="store_true", help="skip the env rows")
    ap.add_argument("--json", metavar="FILE", help="also write the results to this JSON file (a new file, or this "
                    "script's earlier output)")
    args = ap.parse_args(argv)
    try:
        sizes = [int(s) for s in args.sizes.split(",")]
        if not sizes or min(sizes) < 8:
            raise ValueError
    except ValueError:
        ap.error(f"--sizes: expected comma-separated image sides >= 8, got {args.sizes!r}")
    for name in ("threads", "rounds", "steps", "env_steps"):
        if getattr(args, name) < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1")
    try:  # before the work: a path that cannot be written is one line, not a traceback at the end
        out_json = output_file(args.json, "--json", ("rows", "provenance")) if args.json else None
    except BadInput as e:
        return fail(ap.prog, e)

    import numpy as np
    import torch

    from limode.benchmarks import get_benchmark
    from limode.config import get_preset
    from limode.policy.model import Policy
    from limode.policy.language import MINILM_DIM
    from limode.utils import provenance

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    bench = get_benchmark("metaworld")
    pcfg = get_preset("evidence").policy
    B, T = 32, pcfg.history

    def step_fn(obs_mode: str, size: int, cached: bool):
        cfg = type(pcfg)(**{**pcfg.__dict__, "obs_mode": obs_mode, "image_size": size, "frozen_vision": cached})
        shapes = bench.obs_shapes(obs_mode, size)
        pol = Policy(cfg, shapes, bench.action_dim, MINILM_DIM)
        if cached:
            pol.freeze_vision()
        opt = torch.optim.AdamW([p for p in pol.parameters() if p.requires_grad], lr=1e-4)
        obs = {}
        for k, shp in shapes.items():
            if len(shp) == 1:
                obs[k] = torch.randn(B, T, *shp)
            elif cached:
                obs[k] = torch.randn(B, T, pol.encoders[k].feature_dim)
            else:
                obs[k] = torch.randint(0, 256, (B, T, *shp), dtype=torch.uint8)
        batch = {"obs": obs, "lang": torch.randn(B, MINILM_DIM), "actions": torch.rand(B, T, bench.action_dim) * 2 - 1,
                 "valid": torch.ones(B, T, dtype=torch.bool)}

        def step():
            loss, _ = pol(batch)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        return step

    rows = {"state": step_fn("state", 64, False)}
    for s in sizes:
        rows[f"image {s}"] = step_fn("image", s, False)
        rows[f"image {s} cached"] = step_fn("image", s, True)
    envs = {}
    if not args.no_env:
        task = "push-wall-v3"
        for mode, s in [("state", 64)] + [("image", s) for s in sizes]:
            env = bench.make_env(task, mode, s)
            env.reset(0)
            act = np.zeros(bench.action_dim)
            envs["env state" if mode == "state" else f"env {s}"] = lambda env=env, act=act: env.step(act)
    times = {k: [] for k in (*rows, *envs)}
    for _ in range(args.rounds):
        for k, fn in rows.items():
            times[k].append(_time(fn, args.steps))
        for k, fn in envs.items():
            times[k].append(_time(fn, args.env_steps))
    out = {"threads": args.threads, "batch": B, "history": T, "embed_dim": pcfg.embed_dim, "rounds": args.rounds,
           "provenance": provenance(), "rows": {}}
    for k, ts in times.items():
        base = times["env state" if k.startswith("env") else "state"]
        out["rows"][k] = {"ms": 1e3 * statistics.median(ts),
                          "x_state": statistics.median(t / b for t, b in zip(ts, base))}
    for k, r in out["rows"].items():
        print(f"{k:<18} {r['ms']:9.2f} ms   {r['x_state']:6.2f}x state")
    if out_json:
        from limode.utils import write_json_atomic

        write_json_atomic(out_json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
