"""Process helpers of the tests that start, kill and watch real `limode` processes."""
from __future__ import annotations

from pathlib import Path

# a smoke run of three methods as two parallel jobs: a run with worker processes to kill (half the
# preset's epochs: two evaluations per task, each task still a job's step to kill after; success
# may be zero at this budget, and the tests compare records and weights, not success)
ARGS = ["run", "--preset", "smoke", "--methods", "limode,er,tail", "--jobs", "2", "--set", "lifelong.epochs=4"]


def descendants(pid: int) -> set[int]:
    kids: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            kids.setdefault(ppid, []).append(int(d.name))
    out, todo = set(), [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            out.add(c)
            todo.append(c)
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"
