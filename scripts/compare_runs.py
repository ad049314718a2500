"""Whether two `limode run` directories computed the same experiment: every job record (success
matrix, curves, selected checkpoints) and every final checkpoint's tensors, compared exactly.

    python scripts/compare_runs.py RUN_A RUN_B

Prints one line per job and per checkpoint, and exits 1 on any difference (wall times,
provenance and paths are not compared: they differ between any two runs); a directory that holds
no run, or a record or checkpoint that cannot be read, is one line naming it (exit 2).
"""
from __future__ import annotations

import sys
from pathlib import Path

from _cli import BadInput, Parser, directory, fail, json_object

KEYS = ("success_matrix", "curves", "selected", "selected_epoch", "metrics", "router_drift", "trainable_params",
        "replay_bytes_per_task")


def _record(path: Path) -> dict:
    return json_object(path, "a limode job record")


def _weights(path: Path) -> dict:
    from safetensors.torch import load_file

    try:
        return load_file(str(path))
    except Exception as e:  # safetensors' own error types name no file
        raise BadInput(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from None


def _run_dir(path: str) -> Path:
    """A directory that holds a run: run.json, job records or a checkpoint."""
    d = directory(path, "a `limode run` directory")
    if not ((d / "run.json").exists() or any((d / "records").glob("*.json")) or any(d.rglob("model.safetensors"))):
        raise BadInput(f"{d} holds no limode run (no run.json, records/*.json or model.safetensors)")
    return d


def compare(a: Path, b: Path) -> list[str]:
    diffs = []

    def absent(line: str) -> None:  # something one run has and the other lacks: named, and counted
        print(line)
        diffs.append(line)

    recs = sorted(p.relative_to(a) for p in (a / "records").glob("*.json"))
    if not recs:
        absent(f"{a / 'records'}: no job records")
    for rel in recs:
        ra, other = _record(a / rel), b / rel
        if not other.exists():
            absent(f"{rel}: missing in {b}")
            continue
        rb = _record(other)
        bad = [k for k in KEYS if ra.get(k) != rb.get(k)]
        print(f"{rel}: {'same' if not bad else 'DIFFERENT ' + ', '.join(bad)}")
        diffs += [f"{rel}: {k}" for k in bad]
    for ck in sorted(p.parent.relative_to(a) for p in a.rglob("model.safetensors")):
        wa = _weights(a / ck / "model.safetensors")
        other = b / ck / "model.safetensors"
        if not other.exists():
            absent(f"{ck}/model.safetensors: missing in {b}")
            continue
        wb = _weights(other)
        bad = sorted(set(wa) ^ set(wb)) + [k for k in set(wa) & set(wb) if not wa[k].equal(wb[k])]
        print(f"{ck}/model.safetensors: {'same' if not bad else f'DIFFERENT ({len(bad)} tensors, first {bad[0]})'} "
              f"({len(wa)} tensors)")
        diffs += [f"{ck}: {k}" for k in bad[:1]]
    for kind in ("records/*.json", "**/model.safetensors"):  # what only B has
        only_b = sorted({p.relative_to(b) for p in b.glob(kind)} - {p.relative_to(a) for p in a.glob(kind)})
        for rel in only_b:
            absent(f"{rel}: only in {b}")
    return diffs


def main(argv: list[str]) -> int:
    ap = Parser(__file__, __doc__)
    ap.add_argument("run_a", metavar="RUN_A", help="a `limode run` directory")
    ap.add_argument("run_b", metavar="RUN_B", help="the run directory to compare it with")
    args = ap.parse_args(argv)
    try:
        found = compare(_run_dir(args.run_a), _run_dir(args.run_b))
    except BadInput as e:  # a missing directory, an unreadable record or checkpoint: one line, exit 2
        return fail(ap.prog, e)
    print("identical" if not found else f"{len(found)} difference(s)")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
