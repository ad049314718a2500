"""The RAM the coefficient-replay memory takes, read from the process's resident set (VmRSS,
Linux): the small bench's LiMoDE with TASKS + 1 lifelong experts stores ROWS random router inputs
per layer for each of TASKS earlier tasks, then runs one L_RS over all of it (which concatenates
the memory). Prints the memory's own size (`memory_bytes`) and how much the process grew when
storing it and at the first L_RS.

    python scripts/replay_memory_rss.py [--tasks 99] [--rows 1000]
"""
import argparse
import os

import torch


def rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/status") as f:
        return int(next(line for line in f if line.startswith("VmRSS")).split()[1]) / 1024


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tasks", type=int, default=99)
    ap.add_argument("--rows", type=int, default=1000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    from limode.tools import bench as B

    s = B.setup("small")
    pol, banks = B._adapted("limode", s.cfg, B._policy(s.cfg, s.shapes, s.action_dim, "dymoes"), args.tasks + 1)
    start = rss_mb()
    with torch.no_grad():
        for b in banks:
            for _ in range(args.tasks):
                b.remember(torch.randn(args.rows, b.base.in_features))
        stored = rss_mb()
        rows = banks[0].replay_rows(None)
        for b in banks:
            b.replay_loss(rows)
        replayed = rss_mb()
    logical = sum(sum(b.memory_bytes()) for b in banks) / 2**20
    print(f"replay memory {logical:.0f} MB ({args.tasks} tasks x {args.rows} rows x {len(banks)} layers); "
          f"the process grew {stored - start:.0f} MB storing it and {replayed - stored:.0f} MB more at the first L_RS")


if __name__ == "__main__":
    main()
