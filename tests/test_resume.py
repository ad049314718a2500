"""Kill a real `limode run` with SIGKILL at several points, resume it, and compare with an
uninterrupted run field by field (weights included); no worker outlives its killed parent."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from limode.cli import main
from procs import ARGS, alive, descendants

TIMING = {"wall_s", "train_s", "eval_s"}


def _run_and_kill(args: list[str], out: Path, when, timeout: float = 300) -> None:
    """Start `limode ARGS`, SIGKILL the parent alone once when(out, records there before it
    started) holds (never before it starts: the kill is inside this process's work), check its
    workers die."""
    before = {p.name for p in (out / "records").glob("*.json")}
    assert not when(out, before), "the kill point holds before the process starts"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "limode.cli", *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    t0 = time.time()
    while not when(out, before):
        assert proc.poll() is None, f"the run ended before the kill point: {proc.stderr.read().decode()[-2000:]}"
        assert time.time() - t0 < timeout
        time.sleep(0.02)
    workers = descendants(proc.pid)
    proc.kill()
    proc.wait()
    proc.stderr.close()
    deadline = time.time() + 30
    while any(alive(p) for p in workers) and time.time() < deadline:
        time.sleep(0.1)
    assert not [p for p in workers if alive(p)], "workers outlived their SIGKILLed parent"


def _pickles(root: Path) -> list[Path]:
    """Files under `root` that are pickles: a pickle's protocol byte \\x80 first, or torch.save's zip
    holding one (a data.pkl member), or named as one."""
    import zipfile

    found = []
    for f in root.rglob("*"):
        if not f.is_file():
            continue
        head = f.read_bytes()[:4]
        zipped = head.startswith(b"PK") and zipfile.is_zipfile(f) and any(
            n.endswith(".pkl") for n in zipfile.ZipFile(f).namelist())
        if head[:1] == b"\x80" or zipped or f.suffix in (".pt", ".pth", ".pkl", ".pickle"):
            found.append(f)
    return found


def test_no_file_of_a_run_directory_is_a_pickle(reference):
    assert (reference / "results.json").exists() and not _pickles(reference)


def _strip(obj):
    if isinstance(obj, dict):
        return {k: _strip(v) for k, v in obj.items() if k not in TIMING}
    if isinstance(obj, list):
        return [_strip(v) for v in obj]
    return obj


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref") / "run"
    assert main(ARGS + ["--out", str(out)]) == 0
    return out


KILL_POINTS = {  # (run directory, the records it held when the killed process started)
    "during pre-training": lambda out, _: (out / "log.jsonl").exists() and "pretrain_epoch" in (out / "log.jsonl").read_text(),
    "after a task, mid-job": lambda out, _: (out / "state" / "limode-seed0" / "state.json").exists(),
    "after a finished job": lambda out, before: bool({p.name for p in (out / "records").glob("*.json")} - before),
}


def test_killed_run_resumes_to_the_uninterrupted_results(reference, tmp_path):
    """One run killed at each point in turn (the first kill by `limode run`, the later ones by the
    `--resume` that continued it), then resumed to its end."""
    out = tmp_path / "run"
    for i, when in enumerate(KILL_POINTS.values()):
        _run_and_kill(["run", "--resume", str(out)] if i else [*ARGS, "--out", str(out)], out, when)
        assert not (out / "results.json").exists()
        if not i:
            assert main(ARGS + ["--out", str(out)]) == 2  # an unfinished run is not overwritten
    assert main(["run", "--resume", str(out)]) == 0
    got, want = (json.loads((d / "results.json").read_text()) for d in (out, reference))
    assert got["resumed"] is True
    for m in want["methods"]:
        assert _strip(got["methods"][m]) == _strip(want["methods"][m]), m
        a, b = (load_file(d / m / "seed0" / "model.safetensors") for d in (out, reference))
        assert a.keys() == b.keys()
        for k in a:
            assert torch.equal(a[k], b[k]), f"{m}: {k} differs after resuming"
    assert got["config"] == want["config"]
    events = [json.loads(line)["event"] for line in (out / "log.jsonl").read_text().splitlines()]
    assert events[0] == "start" and "resume" in events and events[-1] == "done"
    assert not list(out.rglob(".*.tmp")) and not list(out.glob("state/*"))
    assert not _pickles(out)


def test_run_directory_rules(reference, tmp_path, capsys):
    assert main(ARGS + ["--out", str(reference)]) == 2  # a finished run is not overwritten either
    assert "already holds a finished run" in capsys.readouterr().err
    (tmp_path / "file").write_text("mine")
    assert main(ARGS + ["--out", str(tmp_path / "file")]) == 2
    assert "is a file" in capsys.readouterr().err
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "notes.txt").write_text("mine")
    assert main(ARGS + ["--out", str(tmp_path / "full")]) == 2
    assert "not empty" in capsys.readouterr().err and (tmp_path / "full" / "notes.txt").read_text() == "mine"
    assert main(["run", "--resume", str(tmp_path / "nothing")]) == 2
    assert "no run.json" in capsys.readouterr().err
    assert main(["run", "--resume", str(reference), "--set", "lifelong.epochs=3"]) == 2
    assert "drop --set" in capsys.readouterr().err
    # resuming a finished run redoes nothing and gives its results again
    before = json.loads((reference / "results.json").read_text())
    assert main(["run", "--resume", str(reference)]) == 0
    after = json.loads((reference / "results.json").read_text())
    assert _strip(after["methods"]) == _strip(before["methods"])
    assert after["wall_s"] >= before["wall_s"]  # the first session's time is kept
    assert not Path("MUJOCO_LOG.TXT").exists()


def test_lifelong_command_resumes_from_its_saved_state(reference, tmp_path):
    """`limode lifelong --out D`, its state after the first task kept and everything after it
    removed (as a kill there leaves it), then `--resume D`: the uninterrupted job's record."""
    import shutil

    ck = reference / "pretrain" / "dymoes-seed0"
    # rollouts in this process (--workers 1): the saved state is what is tested, not the rollout pool
    common = ["lifelong", "--preset", "smoke", "--method", "limode", "--checkpoint", str(ck), "--workers", "1"]
    full, cut = tmp_path / "full", tmp_path / "cut"
    assert main(common + ["--out", str(full)]) == 0
    assert main(common + ["--out", str(full)]) == 2  # not overwritten
    # a copy of the run as it stood after task 1: state saved, no record, no results
    assert main(common + ["--out", str(cut), "--tasks", "handle-press-v3"]) == 0
    assert main(["lifelong", "--resume", str(cut)]) == 0  # a finished one: redone from its record
    shutil.rmtree(cut)
    import limode.rundir as rd

    first = tmp_path / "first-state"
    real = rd.save_state

    def keep_first(path, state):
        real(path, state)
        if not first.exists():
            shutil.copytree(path, first)

    rd.save_state = keep_first
    try:
        assert main(common + ["--out", str(cut)]) == 0
    finally:
        rd.save_state = real
    # the saved state is data: a JSON document of schema 1 and one safetensors file, no pickle
    assert sorted(f.name for f in first.iterdir()) == ["state.json", "tensors.safetensors"]
    assert json.loads((first / "state.json").read_text())["schema"] == 1 and not _pickles(first)
    for p in ("records", "results.json", "limode"):
        shutil.rmtree(cut / p) if (cut / p).is_dir() else (cut / p).unlink()
    shutil.copytree(first, rd.state_path(cut, "limode", 0))
    assert main(["lifelong", "--resume", str(cut)]) == 0
    got, want = (json.loads((d / "results.json").read_text()) for d in (cut, full))
    assert _strip(got["methods"]) == _strip(want["methods"])


def test_a_saved_job_with_other_settings_is_refused(reference, tmp_path):
    """A record or state in a job directory (ablation rows reuse theirs) is only taken back by a
    job with the same settings: other tasks, say, are an error instead of stale results."""
    from limode.benchmarks import get_benchmark
    from limode.config import get_preset
    from limode.eval.evaluator import Evaluator
    from limode.engine.demos import prepare_demos
    from limode.engine.run import lifelong

    cfg = get_preset("smoke")
    cfg.lifelong.epochs, cfg.eval.workers, cfg.eval.episodes, cfg.eval.max_steps = 1, 1, 1, 5
    bench = get_benchmark(cfg.benchmark)
    demos = prepare_demos(cfg, bench, cfg.lifelong_tasks)
    ck = reference / "pretrain" / "dense-seed0"
    ev = Evaluator.from_config(bench, cfg)
    try:
        first = lifelong(cfg, bench, "seqft", 0, ck, demos, ev, tmp_path)
        assert lifelong(cfg, bench, "seqft", 0, ck, demos, ev, tmp_path) == first  # same settings: the record
        one = {t: demos[t] for t in list(demos)[:1]}
        with pytest.raises(ValueError, match="saved by a job with other settings"):
            lifelong(cfg, bench, "seqft", 0, ck, one, ev, tmp_path)
    finally:
        ev.close()


def test_a_moved_run_resumes_and_a_foreign_record_is_refused(reference, tmp_path, capsys):
    """The job fingerprint names the backbone by its contents, not its path: a run directory
    copied elsewhere resumes (nothing redone); a record copied in from a run with other settings
    is refused on --resume, naming the file, instead of being merged into results.json."""
    import shutil

    moved = tmp_path / "moved"
    shutil.copytree(reference, moved)
    before = json.loads((moved / "results.json").read_text())
    assert main(["run", "--resume", str(moved)]) == 0
    assert _strip(json.loads((moved / "results.json").read_text())["methods"]) == _strip(before["methods"])
    other = tmp_path / "other"
    assert main(["run", "--preset", "smoke", "--methods", "er", "--set", "lifelong.epochs=1", "--workers", "1",
                 "--out", str(other)]) == 0
    shutil.copy(other / "records" / "er-seed0.json", moved / "records" / "er-seed0.json")
    assert main(["run", "--resume", str(moved)]) == 2
    err = capsys.readouterr().err
    assert "er-seed0.json was saved by a job with other settings" in err


def test_damaged_run_files_are_named_with_their_key(reference, tmp_path, capsys):
    """A hand-edited or damaged results.json or job record: `report` and `--resume` end in one
    line naming the file and the key, and create nothing."""
    import shutil

    cases = {
        "results.json": ([], "the file: expected a JSON object"),
        "records/er-seed0.json": ([], "the file: expected a JSON object (a job record)"),
    }
    rec = json.loads((reference / "records" / "tail-seed0.json").read_text())
    del rec["success_matrix"]
    cases["records/tail-seed0.json"] = (rec, "success_matrix: expected a list of rows, got nothing")
    res = json.loads((reference / "results.json").read_text())
    del res["methods"]["er"]["metrics"]
    cases["results.json "] = (res, "methods.er.metrics: expected an object")
    for name, (content, message) in cases.items():
        run = tmp_path / f"case{len(list(tmp_path.iterdir()))}"
        shutil.copytree(reference, run)
        (run / name.strip()).write_text(json.dumps(content))
        cmd = ["report", str(run)] if name.startswith("results") else ["run", "--resume", str(run)]
        assert main(cmd) == 2, name
        err = capsys.readouterr().err
        assert str(run / name.strip()) in err and message in err, err
        assert not (run / "report").exists()


def test_heldout_demos_measure_the_fit_and_change_nothing_else(reference, tmp_path):
    """`data.heldout_demos=2`: each task's BC NLL on its training windows and on 2 demos it never
    trained on, on the selected checkpoint and after end_task, in the record; the success
    matrix, curves and weights are those of the run without the measurement."""
    import math

    from limode.eval.report import format_fit

    ck = reference / "pretrain" / "dense-seed0"
    common = ["lifelong", "--preset", "smoke", "--method", "tail", "--checkpoint", str(ck), "--workers", "1"]
    assert main(common + ["--out", str(tmp_path / "plain")]) == 0
    assert main(common + ["--out", str(tmp_path / "fit"), "--set", "data.heldout_demos=2"]) == 0
    whole = {d: json.loads((tmp_path / d / "results.json").read_text()) for d in ("plain", "fit")}
    plain, fit = (whole[d]["methods"]["tail"] for d in ("plain", "fit"))
    # the fit table (`limode run` / `lifelong` print it): a row per task with its two NLLs and their gap
    table, r0 = format_fit(whole["fit"]).splitlines(), fit["per_seed"][0]["fit"][0]
    assert format_fit(whole["plain"]) == "" and len(table) == 2 + 2 + 1
    assert f"{r0['train_nll_selected']:.3f}" in table[2] and f"{r0['heldout_nll_selected']:.3f}" in table[2]
    rows = fit["per_seed"][0].pop("fit")
    assert len(rows) == 2
    for r in rows:
        assert set(r) == {"train_nll_selected", "heldout_nll_selected", "train_nll_after", "heldout_nll_after"}
        assert all(math.isfinite(v) for v in r.values())
        assert r["train_nll_after"] == r["train_nll_selected"]  # TAIL's end_task changes nothing
        assert r["heldout_nll_selected"] != r["train_nll_selected"]  # other demos
    assert _strip(fit) == _strip(plain)
    a, b = (load_file(str(tmp_path / d / "tail" / "seed0" / "model.safetensors")) for d in ("plain", "fit"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


OLD_RUN = Path(__file__).parent / "golden" / "_old_run"


def test_an_old_run_directory_with_a_pickled_state_still_resumes(tmp_path):
    """tests/golden/_old_run: `limode run --preset smoke --methods seqft --jobs 1`, made by the code
    before the schema-1 state (be2db52: the job state one pickle, state/seqft-seed0.pt), copied as
    it stood once that pickle was written (after the job's first task; .lock and mujoco.log left
    out), with expected.json the uninterrupted run's record (tasks, success_matrix, curves,
    selected). `--resume` continues from that pickle (the backbone reused, task 1 not redone),
    writes only the new format and finishes with the old code's results (2.3 MB: the pickle holds
    the weights and AdamW moments)."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(OLD_RUN, run, ignore=shutil.ignore_patterns("expected.json"))
    assert (run / "state" / "seqft-seed0.pt").exists() and not (run / "results.json").exists()
    assert main(["run", "--resume", str(run)]) == 0
    events = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    later = events[[e["event"] for e in events].index("resume"):]
    assert any(e["event"] == "job_resumed" and e["next_task"] == 2 for e in later)
    assert not any(e["event"] in ("pretrain_epoch", "pretrain_done") for e in later)
    assert (run / "results.json").exists() and not _pickles(run) and not list(run.glob("state/*"))
    want = json.loads((OLD_RUN / "expected.json").read_text())
    got = json.loads((run / "records" / "seqft-seed0.json").read_text())
    assert {k: got[k] for k in want} == want
