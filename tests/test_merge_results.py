"""scripts/merge_results.py on a real run's results: seeds run separately pool into what one run
of those seeds records; mismatches are refused."""
import contextlib
import copy
import importlib.util
import io
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "results" / "evidence-limode-zen2-7ffdbc1.json"  # a 3-seed LiMoDE run


def _one_seed(res: dict, i: int) -> dict:
    """The results file a `--seeds S` run of seed i alone writes: its method records in
    aggregate's one-seed layout."""
    out = copy.deepcopy(res)
    s = res["seeds"][i]
    out["seeds"] = [s]
    out["config"]["seeds"] = [s]
    for m, rec in res["methods"].items():
        ps = rec["per_seed"][i]
        out["methods"][m] = {**{k: rec[k] for k in ("tasks", "trainable_params", "total_params",
                                                  "replay_bytes_per_task", "eval_epochs")},
                             "success_matrix": ps["success_matrix"], "curves": ps["curves"],
                             "selected": ps["selected"], "metrics": ps["metrics"],
                             "selected_epoch": [ps["selected_epoch"]], "per_seed": [ps]}
    return out


def _script(*args) -> SimpleNamespace:
    """`python scripts/merge_results.py ARGS`, its `main` called in this process (the interpreter
    start and imports paid once): returncode, stdout, stderr."""
    sys.path.insert(0, str(ROOT / "scripts"))  # where the script finds its `_cli`, as when run
    try:
        spec = importlib.util.spec_from_file_location("merge_results", ROOT / "scripts" / "merge_results.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        out, err = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = module.main([str(a) for a in args])
            except SystemExit as e:  # argparse: --help, a usage error
                code = e.code
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    return SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())


def _merge(tmp_path, *files):
    r = _script(tmp_path / "out.json", *files)
    return r, (json.loads((tmp_path / "out.json").read_text()) if r.returncode == 0 else None)


def test_seeds_of_separate_runs_pool_into_the_three_seed_record(tmp_path):
    res = json.loads(RUN.read_text())
    paths = []
    for i in (2, 0, 1):  # any order
        paths.append(tmp_path / f"seed{i}.json")
        paths[-1].write_text(json.dumps(_one_seed(res, i)))
    r, merged = _merge(tmp_path, *paths)
    assert r.returncode == 0, r.stderr
    assert merged["seeds"] == res["seeds"] == merged["config"]["seeds"]
    from limode.eval.report import load_results

    # the file predates final / nbt_selected / replay_drop: load_results computes them from its seeds
    assert set(res["methods"]["limode"]["metrics"]) == {"fwt", "nbt", "auc"}
    want, got = load_results(RUN)["methods"]["limode"], merged["methods"]["limode"]
    assert set(got["metrics"]) == {"fwt", "nbt", "auc", "final", "nbt_selected", "replay_drop"}
    for k in ("success_matrix", "selected_epoch", "eval_epochs", "tasks"):
        assert got[k] == want[k], k
    for k in ("curves", "selected"):
        np.testing.assert_allclose(np.array(got[k], dtype=float), np.array(want[k], dtype=float), rtol=0, atol=1e-12)
    for k in ("metrics", "metrics_std"):
        assert got[k] == pytest.approx(want[k], abs=1e-12)
    assert [p["seed"] for p in got["per_seed"]] == res["seeds"]
    assert f"{want['metrics']['auc']:.3f} ± {want['metrics_std']['auc']:.3f}" in r.stdout
    assert merged["sources"]["limode"]["seeds"] == res["seeds"] and len(merged["sources"]["limode"]["file"]) == 3


def test_overlapping_seeds_other_settings_or_unequal_seed_sets_are_refused(tmp_path):
    res = json.loads(RUN.read_text())
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(_one_seed(res, 0)))
    b.write_text(json.dumps(_one_seed(res, 0)))
    r, _ = _merge(tmp_path, a, b)
    assert r.returncode != 0 and "more than one" in r.stderr
    other = _one_seed(res, 1)
    other["config"]["learners"]["limode"]["replay_split"] = True  # another variant under the same name
    b.write_text(json.dumps(other))
    r, _ = _merge(tmp_path, a, b)
    assert r.returncode != 0 and "other learner settings" in r.stderr
    r, _ = _merge(tmp_path, a, f"{b}:limode=limode-split")  # a variant of its own, but of another seed
    assert r.returncode != 0 and "different seeds" in r.stderr
    other = _one_seed(res, 0)
    other["config"]["learners"]["limode"]["replay_split"] = True
    b.write_text(json.dumps(other))
    r, merged = _merge(tmp_path, a, f"{b}:limode=limode-split")  # the variant on the same seed: a row of its own
    assert r.returncode == 0, r.stderr
    assert merged["seeds"] == [0] and set(merged["methods"]) == {"limode", "limode-split"}


def test_bad_inputs_are_one_line_errors_and_no_input_is_overwritten(tmp_path):
    res = json.loads(RUN.read_text())
    a, b = tmp_path / "a" / "results.json", tmp_path / "b" / "results.json"
    for p, i in ((a, 0), (b, 1)):
        p.parent.mkdir()
        p.write_text(json.dumps(_one_seed(res, i)))
    before = a.read_bytes()

    def run(*args):
        r = _script(*args)
        assert "Traceback" not in r.stderr, r.stderr
        return r

    # the output left out: the first run's own results would have been replaced by the second's rows
    r = run(a, b)
    assert r.returncode == 2 and "is not an earlier merge's output" in r.stderr and a.read_bytes() == before
    r = run(a, a, b)
    assert r.returncode == 2 and "also an input" in r.stderr and a.read_bytes() == before
    bad = tmp_path / "bad.json"
    for content, words in (("{not json", "not valid JSON"), ('{"methods": 5}', "an object of method records")):
        bad.write_text(content)
        r = run(tmp_path / "out.json", a, bad)
        assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = run(tmp_path / "out.json", a, tmp_path / "missing.json")
    assert r.returncode == 2 and "missing.json" in r.stderr
    r = run(tmp_path / "out.json", a, f"{b}:limode=")  # an empty new name
    assert r.returncode == 2 and "both names" in r.stderr
    r = run(tmp_path / "out.json", a, f"{b}:nosuch=x")
    assert r.returncode == 2 and "no method nosuch" in r.stderr
    assert not (tmp_path / "out.json").exists()
    # an earlier merge's output may be written again
    assert run(tmp_path / "out.json", a).returncode == 0
    assert run(tmp_path / "out.json", a).returncode == 0
    r = run("--help")
    assert r.returncode == 0 and "OUT" in r.stdout.upper()
