"""Every script in scripts/ is a command: `--help` works, and a bad argument or input file is one
line on stderr naming it (exit 2, no traceback) with every input left as it was and nothing
written. Only the checks that run before a script's work are exercised here (no training, no
timing runs); the scripts' results are tested in test_merge_results.py and test_float_fingerprint.py."""
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ROOT / "scripts"
RESULTS = ROOT / "results" / "evidence-limode-zen2-7ffdbc1.json"  # a finished 3-seed run's results.json
ALL = ("compare_runs.py", "float_fingerprint.py", "grouped_alternatives.py", "image_cost.py", "merge_results.py",
       "replay_memory_rss.py", "routing_coefficients.py")


def _script(name: str, *args, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPTS / name), *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=120, env={**os.environ, "MUJOCO_GL": "egl"})


def _tree(root: Path) -> dict:
    """Every file under `root` with its bytes: what a refused command must leave unchanged."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _refused(r: subprocess.CompletedProcess, name: str, *words: str) -> str:
    assert r.returncode == 2, (r.returncode, r.stdout[-2000:], r.stderr[-2000:])
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"{name}: error: "), r.stderr
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]


def test_every_python_script_is_listed_here():
    assert sorted(p.name for p in SCRIPTS.glob("*.py") if not p.name.startswith("_")) == sorted(ALL)


@pytest.mark.parametrize("name", ALL)
def test_help(name):
    r = _script(name, "--help")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: {name}") and r.stderr == ""
    first = (SCRIPTS / name).read_text().split('"""')[1].split()[:3]  # the docstring is the description
    assert " ".join(first) in " ".join(r.stdout.split())


def test_compare_runs_bad_input(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    (a / "records").mkdir(parents=True)
    (b / "records").mkdir(parents=True)
    (a / "records" / "limode-seed0.json").write_text("{not json")
    (b / "records" / "limode-seed0.json").write_text(json.dumps({"success_matrix": [[1.0]]}))
    (tmp_path / "empty").mkdir()
    before = _tree(tmp_path)
    _refused(_script("compare_runs.py", tmp_path / "nosuch", b), "compare_runs.py", str(tmp_path / "nosuch"),
             "no such directory")
    _refused(_script("compare_runs.py", a, tmp_path / "empty"), "compare_runs.py", str(tmp_path / "empty"),
             "holds no limode run")
    _refused(_script("compare_runs.py", a, b), "compare_runs.py", str(a / "records" / "limode-seed0.json"),
             "not valid JSON")
    (a / "records" / "limode-seed0.json").write_text("[1, 2]")
    before["a/records/limode-seed0.json"] = b"[1, 2]"
    _refused(_script("compare_runs.py", a, b), "compare_runs.py", "expected a limode job record")
    (a / "model.safetensors").write_bytes(b"garbage")
    (a / "records" / "limode-seed0.json").write_text(json.dumps({"success_matrix": [[1.0]]}))
    before.update({"a/model.safetensors": b"garbage", "a/records/limode-seed0.json":
                   json.dumps({"success_matrix": [[1.0]]}).encode()})
    _refused(_script("compare_runs.py", a, b), "compare_runs.py", str(a / "model.safetensors"),
             "not a readable safetensors file")
    _refused(_script("compare_runs.py", a), "compare_runs.py", "RUN_B")  # a usage error is one line too
    assert _tree(tmp_path) == before


@pytest.mark.parametrize("name,keys", [("float_fingerprint.py", "train, env"), ("image_cost.py", "rows, provenance")])
def test_a_json_output_never_replaces_another_file(tmp_path, name, keys):
    """The output path is checked before the work: a file the script did not write (here a copy
    of a run's results) is not overwritten, a folder or a path under a file is refused."""
    mine = tmp_path / "results.json"
    shutil.copy(RESULTS, mine)
    (tmp_path / "folder").mkdir()
    before = _tree(tmp_path)
    _refused(_script(name, "--json", mine), name, str(mine), "not overwritten", keys)
    _refused(_script(name, "--json", tmp_path / "folder"), name, "is a directory")
    _refused(_script(name, "--json", mine / "out.json"), name, f"{mine} is a file")
    assert _tree(tmp_path) == before


def test_bad_values_are_one_line(tmp_path):
    cases = [("merge_results.py", [], "the following arguments are required: out"),
             ("grouped_alternatives.py", ["--rounds", "3"], "unrecognized arguments: --rounds 3"),
             ("image_cost.py", ["--threads", "0"], "--threads must be >= 1"),
             ("image_cost.py", ["--sizes", "32,,4"], "--sizes: expected comma-separated image sides >= 8"),
             ("image_cost.py", ["--rounds", "many"], "argument --rounds: invalid int value: 'many'"),
             ("replay_memory_rss.py", ["--tasks", "0"], "argument --tasks: must be >= 1, got 0"),
             ("replay_memory_rss.py", ["--rows", "-5"], "argument --rows: must be >= 1, got -5"),
             ("routing_coefficients.py", [tmp_path, "--windows", "0"], "argument --windows: must be >= 1, got 0")]
    for name, args, words in cases:
        _refused(_script(name, *args, cwd=tmp_path), name, words)
    assert _tree(tmp_path) == {}  # nothing written


def test_routing_coefficients_bad_run_directory(tmp_path):
    run = tmp_path / "run"
    run.mkdir()
    name = "routing_coefficients.py"
    _refused(_script(name, tmp_path / "nosuch"), name, str(tmp_path / "nosuch"), "no such directory")
    _refused(_script(name, run), name, str(run / "results.json"), "no such file")
    for text, words in [("{oops", "not valid JSON"), ("[1]", "got a JSON list"), ('{"methods": 5}', "no 'config' key"),
                        ('{"config": 5}', "'config' is a JSON int")]:
        (run / "results.json").write_text(text)
        _refused(_script(name, run), name, str(run / "results.json"), words)
    shutil.copy(RESULTS, run / "results.json")  # a real run's results, without its checkpoints
    before = _tree(tmp_path)
    _refused(_script(name, run), name, str(run / "limode" / "seed0"), "no LiMoDE checkpoint")
    assert _tree(tmp_path) == before
