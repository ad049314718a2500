"""`limode report` on real run directories, opened in a real headless browser (Debian's chromium)."""
from __future__ import annotations

import json
import re
import shutil
import subprocess

import pytest

from limode.cli import main

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _browser_dom(path) -> str:
    if CHROMIUM is None:
        pytest.fail("chromium is not installed (apt-get install chromium): the report test needs a real browser")
    out = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--virtual-time-budget=5000",
                          "--dump-dom", path.resolve().as_uri()], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("runs")
    args = ["run", "--preset", "smoke", "--methods", "limode,er", "--set", "lifelong.epochs=1", "--set",
            "eval.episodes=1", "--workers", "1"]
    assert main(args + ["--out", str(root / "a")]) == 0
    assert main(args + ["--seeds", "0,1", "--out", str(root / "b")]) == 0
    return root / "a", root / "b"


def test_report_of_one_run_loads_every_figure_in_a_browser(two_runs, capsys):
    a, _ = two_runs
    assert main(["report", str(a)]) == 0
    page = a / "report" / "report.html"
    dom = _browser_dom(page)
    m = re.search(r'data-figures="(\d+)/(\d+)"', dom)
    assert m, "the page's load script did not run"
    loaded, total = map(int, m.groups())
    assert total == 2 + 2 * 2 and loaded == total  # bars, costs, matrix + curves per method
    assert "figures: 6 of 6 loaded" in dom
    res = json.loads((a / "results.json").read_text())
    for method, rec in res["methods"].items():
        assert f"<td>{method}</td>" in dom and f"{rec['metrics']['auc']:.3f}" in dom
    assert (a / "report" / "run0_limode_curves.png").read_bytes()[:4] == b"\x89PNG"
    assert '"commit"' in dom or '"limode"' in dom  # versions shown


def test_report_runs_and_embeds_the_routing_analysis(two_runs, tmp_path, capsys):
    a, _ = two_runs
    # a wrong run directory fails before any checkpoint is analysed
    assert main(["report", str(a), str(tmp_path / "typo"), "--analyze", "1", "--out", str(tmp_path / "rep")]) == 2
    assert "results.json not found" in capsys.readouterr().err
    assert not (a / "limode" / "seed0" / "analysis").exists() and not (tmp_path / "rep").exists()
    assert main(["report", str(a), "--analyze", "1", "--out", str(tmp_path / "rep")]) == 0
    assert (a / "limode" / "seed0" / "analysis" / "routing.json").exists()  # LiMoDE's checkpoint analysed
    assert not (a / "er" / "seed0" / "analysis").exists()  # a dense policy has no routing
    dom = _browser_dom(tmp_path / "rep" / "report.html")
    m = re.search(r'data-figures="(\d+)/(\d+)"', dom)
    assert m and m.group(1) == m.group(2) and int(m.group(2)) == 6 + 5  # + the analysis figures
    assert "routing, k vs dynamics (limode analyze)" in dom


def test_report_of_several_runs_side_by_side(two_runs, tmp_path, capsys):
    a, b = two_runs
    assert main(["report", str(a), str(b)]) == 2  # where to write must be said
    assert "--out" in capsys.readouterr().err
    assert main(["report", str(a), str(b), "--out", str(tmp_path / "rep")]) == 0
    dom = _browser_dom(tmp_path / "rep" / "report.html")
    m = re.search(r'data-figures="(\d+)/(\d+)"', dom)
    assert m and m.group(1) == m.group(2) and int(m.group(2)) >= 10  # 2 bars + 2 x 2 per run (+ analyses)
    assert "a / limode" in dom or "<td>a</td>" in dom
    assert "±" in dom  # run b has two seeds: mean ± std
    assert main(["report", str(tmp_path / "missing")]) == 2
    assert "results.json not found" in capsys.readouterr().err
    assert not (tmp_path / "missing").exists()  # nothing created where nothing was found
    (tmp_path / "empty").mkdir()
    assert main(["report", str(tmp_path / "empty")]) == 2
    assert list((tmp_path / "empty").iterdir()) == []  # a later `limode run --out` there is not refused


def test_runs_of_the_same_name_get_distinct_labels(tmp_path):
    from limode.eval.html import _labels

    runs = [tmp_path / "x" / "run", tmp_path / "y" / "run"]
    assert _labels(runs, [{}, {}]) == ["x/run", "y/run"]
    assert _labels(runs[:1], [{"preset": "smoke"}]) == ["smoke"]
