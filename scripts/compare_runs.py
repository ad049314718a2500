"""Whether two `limode run` directories computed the same experiment: every job record (success
matrix, curves, selected checkpoints) and every final checkpoint's tensors, compared exactly.

    python scripts/compare_runs.py RUN_A RUN_B

Prints one line per job and per checkpoint, and exits 1 on any difference (wall times,
provenance and paths are not compared: they differ between any two runs).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from safetensors.torch import load_file

KEYS = ("success_matrix", "curves", "selected", "selected_epoch", "metrics", "router_drift", "trainable_params",
        "replay_bytes_per_task")


def compare(a: Path, b: Path) -> list[str]:
    diffs = []

    def absent(line: str) -> None:  # something one run has and the other lacks: named, and counted
        print(line)
        diffs.append(line)

    recs = sorted(p.relative_to(a) for p in (a / "records").glob("*.json"))
    if not recs:
        absent(f"{a / 'records'}: no job records")
    for rel in recs:
        ra, other = json.loads((a / rel).read_text()), b / rel
        if not other.exists():
            absent(f"{rel}: missing in {b}")
            continue
        rb = json.loads(other.read_text())
        bad = [k for k in KEYS if ra.get(k) != rb.get(k)]
        print(f"{rel}: {'same' if not bad else 'DIFFERENT ' + ', '.join(bad)}")
        diffs += [f"{rel}: {k}" for k in bad]
    for ck in sorted(p.parent.relative_to(a) for p in a.rglob("model.safetensors")):
        wa = load_file(str(a / ck / "model.safetensors"))
        other = b / ck / "model.safetensors"
        if not other.exists():
            absent(f"{ck}/model.safetensors: missing in {b}")
            continue
        wb = load_file(str(other))
        bad = sorted(set(wa) ^ set(wb)) + [k for k in set(wa) & set(wb) if not wa[k].equal(wb[k])]
        print(f"{ck}/model.safetensors: {'same' if not bad else f'DIFFERENT ({len(bad)} tensors, first {bad[0]})'} "
              f"({len(wa)} tensors)")
        diffs += [f"{ck}: {k}" for k in bad[:1]]
    for kind in ("records/*.json", "**/model.safetensors"):  # what only B has
        only_b = sorted({p.relative_to(b) for p in b.glob(kind)} - {p.relative_to(a) for p in a.glob(kind)})
        for rel in only_b:
            absent(f"{rel}: only in {b}")
    return diffs


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    found = compare(Path(sys.argv[1]), Path(sys.argv[2]))
    print("identical" if not found else f"{len(found)} difference(s)")
    sys.exit(1 if found else 0)
