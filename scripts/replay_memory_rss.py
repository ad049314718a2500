"""The RAM the coefficient-replay memory takes, read from the process's resident set (VmRSS,
Linux) and its peak (VmHWM): the small bench's LiMoDE with TASKS + 1 lifelong experts stores
ROWS random router inputs per layer for each of TASKS earlier tasks, then runs one L_RS over all
of it (which concatenates the memory). Prints the memory's own size (`memory_bytes`), how much
the process grew storing it and at the first L_RS, and how far its peak rose during that L_RS.

    python scripts/replay_memory_rss.py [--tasks 99] [--rows 1000]

Linux only (it reads /proc/PID/status).
"""
import os
import sys

from limode.typed import int_in
from _cli import BadInput, Parser, fail


def rss_mb(field: str = "VmRSS") -> float:
    """VmRSS (resident now) or VmHWM (the peak so far) of this process, MB."""
    try:
        f = open(f"/proc/{os.getpid()}/status")
    except OSError as e:
        raise BadInput(f"/proc/{os.getpid()}/status cannot be read ({e.strerror}): this script reads the resident "
                       f"set from Linux's /proc") from None
    with f:
        return int(next(line for line in f if line.startswith(field)).split()[1]) / 1024


def main(argv: list[str]) -> int:
    ap = Parser(__file__, __doc__)
    ap.add_argument("--tasks", type=int_in(1), default=99, help="earlier tasks stored (default 99)")
    ap.add_argument("--rows", type=int_in(1), default=1000, help="router inputs stored per task and layer "
                    "(default 1000)")
    args = ap.parse_args(argv)
    try:
        rss_mb()  # a first read: no /proc (not Linux) is one line before the work
    except BadInput as e:
        return fail(ap.prog, e)
    import torch

    torch.set_num_threads(1)
    from limode.tools import bench as B

    s = B.setup("small")
    pol, banks = B._adapted("limode", s.cfg, B._policy(s.cfg, s.shapes, s.action_dim, "dymoes"), args.tasks + 1)
    start = rss_mb()
    with torch.no_grad():
        for b in banks:
            for _ in range(args.tasks):
                b.remember(torch.randn(args.rows, b.base.in_features))
        stored, stored_peak = rss_mb(), rss_mb("VmHWM")
        rows = banks[0].replay_rows(None)
        for b in banks:
            b.replay_loss(rows)
        replayed, replayed_peak = rss_mb(), rss_mb("VmHWM")
    logical = sum(sum(b.memory_bytes()) for b in banks) / 2**20
    print(f"replay memory {logical:.0f} MB ({args.tasks} tasks x {args.rows} rows x {len(banks)} layers); "
          f"the process grew {stored - start:.0f} MB storing it and {replayed - stored:.0f} MB more at the first L_RS "
          f"(its peak rose {max(0.0, replayed_peak - stored_peak):.0f} MB there)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
