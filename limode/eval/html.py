"""`limode report`: one self-contained HTML page (figures embedded) and the PNGs beside it.

For one or several run directories (an ablation or seed sweep side by side): the metric table
(mean ± std over seeds, the per-seed values), FWT / NBT / AUC bars, trainable parameters and
replay memory, per method its success matrix and learning curves (the selected checkpoint
marked), and each run's config, versions and wall times. The page counts its figures once loaded
and says so at the top (a figure that failed to load is visible, and tests read the count).
"""
from __future__ import annotations

import base64
import html
import json
import time
from pathlib import Path

import numpy as np

from limode.eval import plots
from limode.eval.metrics import COLUMNS as METRIC_COLUMNS  # the table's metric columns (± population std)
from limode.utils import atomic_write


def _load(run_dir: Path) -> dict:
    path = Path(run_dir) / "results.json"
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: `limode report` reads finished runs (limode run / lifelong)")
    from limode.eval.report import load_results

    return load_results(path)


def _eval_epochs(res: dict) -> list[int] | None:
    """The epochs a task's curve was measured at (0, eval_every, ..., epochs), from the run's config."""
    from limode.config import TrainConfig, from_dict

    life = (res.get("config") or {}).get("lifelong")
    return from_dict(TrainConfig, life).eval_epochs() if life else None


def _fmt(m: dict, sd: dict | None, key: str) -> str:
    return f"{m[key]:.3f}" + (f" ± {sd[key]:.3f}" if sd else "")


def _labels(run_dirs: list[Path], results: list[dict]) -> list[str]:
    """One label per run: its preset when alone, else its directory name, made distinct by as
    many parent folders as it takes (two runs both named `run` are `a/run` and `b/run`)."""
    if len(run_dirs) == 1:
        return [results[0].get("preset") or Path(run_dirs[0]).name]
    parts = [Path(d).resolve().parts for d in run_dirs]
    for depth in range(1, max(len(p) for p in parts) + 1):
        labels = ["/".join(p[-depth:]) for p in parts]
        if len(set(labels)) == len(labels):
            return labels
    return [f"{lab} ({i + 1})" for i, lab in enumerate(labels)]  # the same directory given twice


def report_dir(run_dirs: list[Path], out: Path | None = None) -> Path:
    """Where the report of `run_dirs` goes: `out`, or the one run's RUN_DIR/report. Every run's
    results.json is read here too, so that a wrong directory fails before anything is written."""
    if out is None and len(run_dirs) != 1:
        raise ValueError("several run directories: say where the report goes with --out DIR")
    for d in run_dirs:
        _load(d)
    return Path(out) if out is not None else Path(run_dirs[0]) / "report"


def write_report(run_dirs: list[Path], out: Path | None = None) -> Path:
    """Write out/report.html and out/*.png for the finished runs in `run_dirs` (default out: the
    one run's RUN_DIR/report); returns the HTML path.
    The routing figures of `limode analyze` are included for every final checkpoint that has them
    (CHECKPOINT/analysis/; `limode.tools.analyze.analyze_missing` makes them, `limode report --analyze N`)."""
    out = report_dir(run_dirs, out)
    runs = [(Path(d), _load(d)) for d in run_dirs]  # every input read before anything is created
    out.mkdir(parents=True, exist_ok=True)
    labels = _labels([d for d, _ in runs], [res for _, res in runs])
    figs: list[tuple[str, Path]] = []
    rows, bars, costs = [], [], []
    for i, (d, res) in enumerate(runs):
        label = labels[i]
        epochs = _eval_epochs(res)
        for m, rec in res["methods"].items():
            name = f"{label} / {m}" if len(runs) > 1 else m
            mt, sd = rec["metrics"], rec.get("metrics_std")
            per = rec.get("per_seed") or []
            rb = rec.get("replay_bytes_per_task") or []
            wall = [p["wall_s"] for p in per if p.get("wall_s") is not None]
            rows.append({"run": label, "method": m, **{k: _fmt(mt, sd, k) for k, _ in METRIC_COLUMNS},
                         "per_seed": " / ".join(f"{p['metrics']['auc']:.3f}" for p in per if p.get("metrics")),
                         "trainable": f"{rec['trainable_params']:,}",
                         "replay": f"{np.mean(rb) / 2**20:.2f} MB" if rb else "-",
                         "wall": f"{np.mean(wall):.0f} s" if wall else "-"})
            bars.append((name, mt, sd))
            costs.append((name, rec["trainable_params"], float(np.mean(rb)) / 2**20 if rb else 0.0))
            stem = f"run{i}_{m}"
            figs.append((f"{name}: success matrix (row k: after learning task k)",
                         plots.success_heatmap(rec["success_matrix"], rec["tasks"], name, out / f"{stem}_matrix.png")))
            figs.append((f"{name}: success while each task trains (star: the selected checkpoint)",
                         plots.learning_curves(rec["curves"], rec["selected"], rec["tasks"],
                                               epochs or list(range(len(rec["curves"][0]))), name,
                                               out / f"{stem}_curves.png")))
            for s in res.get("seeds") or [0]:  # routing figures of `limode analyze`, where it was run
                an = Path(d) / m / f"seed{s}" / "analysis"
                for png in sorted(an.glob("*.png")) if an.is_dir() else ():
                    figs.append((f"{name} seed {s}: routing, {png.stem.replace('_', ' ')} (limode analyze)", png))
    figs.insert(0, ("trainable parameters and replay memory", plots.cost_bars(costs, out / "costs.png")))
    figs.insert(0, ("FWT / NBT / AUC", plots.metric_bars(bars, out / "metrics.png")))
    page = _page(runs, rows, figs)
    path = out / "report.html"
    with atomic_write(path) as tmp:
        tmp.write_text(page)
    return path


def _img(path: Path) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode()
    return f'<img alt="{html.escape(path.name)}" src="data:image/png;base64,{data}">'


def _page(runs, rows, figs) -> str:
    e = html.escape
    cols = [("run", "run"), ("method", "method"), *METRIC_COLUMNS,
            ("per_seed", "AUC per seed"), ("trainable", "trainable params"), ("replay", "replay / task"),
            ("wall", "wall time per seed")]
    head = "".join(f"<th>{e(t)}</th>" for _, t in cols)
    body = "".join("<tr>" + "".join(f"<td>{e(str(r[k]))}</td>" for k, _ in cols) + "</tr>" for r in rows)
    figures = "".join(f"<figure>{_img(p)}<figcaption>{e(c)}</figcaption></figure>" for c, p in figs)
    details = []
    for d, res in runs:
        prov = res.get("provenance") or {}
        info = (f"benchmark {res.get('benchmark')}, preset {res.get('preset')}, seeds {res.get('seeds')}, "
                f"wall time {res.get('wall_s', '-')} s" + (", resumed" if res.get("resumed") else ""))
        details.append(f"<h3>{e(str(d))}</h3><p>{e(info)}</p><p>versions: {e(json.dumps(prov))}</p>"
                       f"<details><summary>config</summary><pre>{e(json.dumps(res.get('config'), indent=1))}</pre>"
                       f"</details>")
    return f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>limode report</title>
<style>
body {{ font-family: sans-serif; margin: 2em; max-width: 1200px; }}
table {{ border-collapse: collapse; }} td, th {{ border: 1px solid #ccc; padding: 3px 8px; text-align: right; }}
td:nth-child(-n+2), th:nth-child(-n+2) {{ text-align: left; }}
figure {{ display: inline-block; margin: 1em; vertical-align: top; }} img {{ max-width: 100%; }}
figcaption {{ font-size: 0.85em; color: #444; }} #figures-status.bad {{ color: #b00; font-weight: bold; }}
</style></head>
<body>
<h1>limode report</h1>
<p>{e(str(len(runs)))} run(s), generated {e(time.strftime('%Y-%m-%d %H:%M:%S'))}.
<span id="figures-status">figures: loading</span></p>
<h2>Metrics</h2>
<table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>
<p>FWT, NBT and AUC as LIBERO computes them; NBT is forgetting (lower is better).</p>
<h2>Figures</h2>
{figures}
<h2>Runs</h2>
{''.join(details)}
<script>
window.addEventListener("load", () => {{
  const imgs = [...document.images];
  const ok = imgs.filter(i => i.complete && i.naturalWidth > 0).length;
  const s = document.getElementById("figures-status");
  s.textContent = `figures: ${{ok}} of ${{imgs.length}} loaded`;
  if (ok < imgs.length) s.className = "bad";
  document.body.dataset.figures = `${{ok}}/${{imgs.length}}`;
}});
</script>
</body></html>
"""
