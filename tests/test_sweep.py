"""`limode sweep` on a real local Ray cluster: the smoke preset, 2 cells x 2 seeds."""
from __future__ import annotations

import json

import pytest

from limode.cli import main
from limode.tools.sweep import ONE_AT_A_TIME, cell_config, cell_name, parse_grid, resolve_cells


def test_grid_cells_are_the_product_of_the_axes():
    cells = parse_grid(["limode.top_k=1,2", "dymoes.ranks=[8,8,8,8],[4,8,16,32]"])
    assert cells == [["limode.top_k=1", "dymoes.ranks=[8,8,8,8]"], ["limode.top_k=1", "dymoes.ranks=[4,8,16,32]"],
                     ["limode.top_k=2", "dymoes.ranks=[8,8,8,8]"], ["limode.top_k=2", "dymoes.ranks=[4,8,16,32]"]]
    assert len({cell_name(c) for c in cells}) == 4
    with pytest.raises(ValueError, match="section.field"):
        parse_grid(["limode.top_k"])


def test_a_one_at_a_time_table_is_the_defaults_then_each_change_alone():
    """`--table dymoes-choices`: the preset's DyMoES, then each of the paper's Tab. 5(b) choices on
    its own (not their product); crossed with a grid axis when one is given too."""
    cells = resolve_cells([], ("dymoes-choices",))
    assert cells == [[]] + [[a] for a in ONE_AT_A_TIME["dymoes-choices"]]
    assert {cell_name(c) for c in cells} >= {"default", "dymoes.token_wise=false", "dymoes.rdr_weight=0"}
    cfgs = [cell_config("smoke", c, None, None) for c in cells]
    assert [c.dymoes.token_wise for c in cfgs].count(False) == 1 and cfgs[0].dymoes == cfg_default_dymoes()
    crossed = resolve_cells(["limode.top_k=1,2"], ("dymoes-choices",))
    assert len(crossed) == 2 * len(cells) and crossed[1] == ["limode.top_k=1", ONE_AT_A_TIME["dymoes-choices"][0]]
    with pytest.raises(ValueError, match="unknown; available"):
        resolve_cells([], ("no-such-table",))


def cfg_default_dymoes():
    from limode.config import get_preset

    return get_preset("smoke").dymoes


def test_sweep_runs_cells_on_ray_and_skips_finished_ones(tmp_path, capsys):
    out = tmp_path / "sw"
    args = ["sweep", "--preset", "smoke", "--grid", "limode.top_k=1,2", "--seeds", "0,1", "--methods", "limode",
            "--set", "lifelong.epochs=1", "--set", "eval.episodes=1", "--set", "eval.workers=1", "--out", str(out)]
    assert main(args + ["--grid", "limode.rank=zero"]) == 2  # a bad value: refused before Ray starts
    assert "LiMoDEConfig.rank" in capsys.readouterr().err and not out.exists()
    assert main(args) == 0
    printed = capsys.readouterr().out
    res = json.loads((out / "sweep.json").read_text())
    assert [r["cell"] for r in res["rows"]] == ["limode.top_k=1", "limode.top_k=2"]
    for r in res["rows"]:
        cell = json.loads((out / r["cell"] / "results.json").read_text())
        assert cell["seeds"] == [0, 1] and len(r["per_seed_auc"]) == 2
        assert cell["config"]["learners"]["limode"]["top_k"] == int(r["cell"][-1])
        assert r["metrics"] == cell["methods"]["limode"]["metrics"] and "metrics_std" in cell["methods"]["limode"]
    assert "limode.top_k=2" in printed and (out / "report" / "report.html").exists()
    stamp = (out / "limode.top_k=1" / "results.json").stat().st_mtime_ns
    assert main(args) == 0  # a rerun: both cells finished, nothing redone
    assert "finished, skipped" in capsys.readouterr().out
    assert (out / "limode.top_k=1" / "results.json").stat().st_mtime_ns == stamp


def test_every_named_table_applies_to_the_presets_it_is_for():
    """Each assignment of GRIDS and ONE_AT_A_TIME names a real config field and value: a renamed
    field fails here, not in the middle of a sweep."""
    from limode.tools.sweep import GRIDS

    for name in [*GRIDS, *ONE_AT_A_TIME]:
        for cell in resolve_cells([], (name,)):
            for preset in ("quick", "evidence"):
                cfg = cell_config(preset, cell, None, None)  # an unknown field or bad value raises
                for a in cell:
                    section, field = a.split("=", 1)[0].split(".")
                    where = getattr(cfg, section) if hasattr(cfg, section) else cfg.learners[section]
                    assert hasattr(where, field), (name, a)
    with pytest.raises(ValueError):
        cell_config("quick", ["dymoes.no_such_field=1"], None, None)
