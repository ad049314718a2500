"""`limode ablate` on a real (smoke) run: rows reuse the run's checkpoints and change one switch."""
import json
import shutil

from limode.cli import main


def test_ablate_reruns_limode_with_one_switch_per_row(smoke_run, tmp_path, capsys):
    run = shutil.copytree(smoke_run[0], tmp_path / "run")  # `limode run --preset smoke` (conftest.py), ablated in place
    assert main(["ablate", str(run), "--rows", "default,dense,top1", "--tasks", "1", "--jobs", "2"]) == 0
    table = capsys.readouterr().out
    assert "dense" in table and "top1" in table
    out = json.loads((run / "ablations-tasks1.json").read_text())  # the first task of two: apart
    assert not (run / "ablations.json").exists()
    assert out["tasks"] == ["handle-press-v3"] and list(out["rows"]) == ["default", "dense", "top1"]
    assert out["pending"] == []
    assert out["rows"]["top1"]["sets"] == ["limode.top_k=1"] and out["rows"]["dense"]["backbone"] == "dense"
    # each row's final checkpoint: the dense row's LiMoEAM sits on the dense FFNs, top1 keeps its k
    dense = json.loads((run / "ablations" / "dense-tasks1" / "limode" / "seed0" / "config.json").read_text())
    top1 = json.loads((run / "ablations" / "top1-tasks1" / "limode" / "seed0" / "config.json").read_text())
    assert dense["policy"]["moe"] is None and top1["policy"]["moe"] is not None
    assert top1["adapters"]["top_k"] == 1
    # a later call on the same tasks adds its row and keeps the earlier ones (its jobs' records reused)
    assert main(["ablate", str(run), "--rows", "top1,top3", "--tasks", "1", "--jobs", "2"]) == 0
    capsys.readouterr()
    again = json.loads((run / "ablations-tasks1.json").read_text())
    assert list(again["rows"]) == ["default", "dense", "top1", "top3"]
    assert again["rows"]["top1"]["metrics"] == out["rows"]["top1"]["metrics"]
    # rows made from other settings are not mixed into the table (here: a table of another version)
    (run / "ablations-tasks1.json").write_text(json.dumps({**again, "settings": "other"}))
    assert main(["ablate", str(run), "--rows", "top3", "--tasks", "1", "--jobs", "2"]) == 0
    assert "replaced by this call's" in capsys.readouterr().out
    assert list(json.loads((run / "ablations-tasks1.json").read_text())["rows"]) == ["top3"]
    assert main(["ablate", str(run), "--rows", "nope"]) == 2
    assert "unknown ablation row" in capsys.readouterr().err


def test_run_reuses_pretrained_checkpoints_of_the_same_settings(smoke_run, tmp_path, capsys):
    common = ["run", "--preset", "smoke", "--methods", "limode", "--jobs", "1"]
    # a: `limode run --preset smoke` (conftest.py; LiMoDE's job among the other methods'), copied to be edited below
    shutil.copytree(smoke_run[0], tmp_path / "a")
    assert main(common + ["--pretrained", str(tmp_path / "a"), "--out", str(tmp_path / "b")]) == 0
    a, b = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("a", "b"))
    assert a["methods"]["limode"]["success_matrix"] == b["methods"]["limode"]["success_matrix"]
    assert a["methods"]["limode"]["curves"] == b["methods"]["limode"]["curves"]
    assert not (tmp_path / "b" / "pretrain").exists()  # nothing pre-trained again
    capsys.readouterr()
    assert main(common + ["--pretrained", str(tmp_path / "a"), "--set", "pretrain.lr=0.5",
                          "--out", str(tmp_path / "c")]) == 2
    assert "not reused" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()  # refused before laid out: the same --out works once fixed
    # a run and a backbone made before `policy.frozen_vision` existed (their files lack it) resume and are reused
    def strip(f, policy_of):
        d = json.loads(f.read_text())
        del policy_of(d)["frozen_vision"]
        f.write_text(json.dumps(d))

    strip(tmp_path / "a" / "run.json", lambda d: d["config"]["policy"])
    assert main(["run", "--resume", str(tmp_path / "a")]) == 0
    strip(tmp_path / "a" / "pretrain" / "dymoes-seed0" / "config.json", lambda d: d["policy"])
    # (one epoch, in-process rollouts: only the backbone's reuse is checked here)
    assert main(common + ["--pretrained", str(tmp_path / "a"), "--set", "lifelong.epochs=1", "--workers", "1",
                          "--out", str(tmp_path / "e")]) == 0
    assert not (tmp_path / "e" / "pretrain").exists()
    capsys.readouterr()
    # --pretrained must name a run directory holding every backbone the methods need
    empty = tmp_path / "empty"
    empty.mkdir()
    for given, words in ((tmp_path / "missing", "no such directory"),
                         (tmp_path / "a" / "pretrain" / "dymoes-seed0", "checkpoint directory"),
                         (empty, "lacks dymoes-seed0")):
        assert main(common + ["--pretrained", str(given), "--out", str(tmp_path / "d")]) == 2
        assert words in capsys.readouterr().err and not (tmp_path / "d").exists()
    shutil.rmtree(tmp_path / "a" / "pretrain" / "dense-seed0")  # as a LiMoDE-only run leaves it: no dense backbone
    assert main(["run", "--preset", "smoke", "--methods", "limode,seqft", "--pretrained", str(tmp_path / "a"),
                 "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "lacks dense-seed0" in err and "dymoes-seed0" in err and not (tmp_path / "d").exists()
    # `ablate` on the run made with --pretrained finds the backbone where its run.json says
    assert main(["ablate", str(tmp_path / "b"), "--rows", "top1", "--tasks", "1"]) == 0
    assert (tmp_path / "b" / "ablations-tasks1.json").exists()  # the first of its two tasks


def test_every_row_names_real_fields_and_applies_to_every_preset():
    """The rows' assignments come from typed field references (`field_path`): each resolves to a
    field of the config it is applied to, on every preset a run (and so `limode ablate`) starts from."""
    import copy

    import pytest

    from limode.config import PRESETS, apply_set, field_path, get_preset, RunConfig
    from limode.learners.limode import LiMoDEConfig
    from limode.sections import DyMoESConfig, TrainConfig
    from limode.tools.ablations import PAPER_ROWS, REPLAY_ROWS, ROWS

    assert set(PAPER_ROWS) <= set(ROWS) and set(REPLAY_ROWS) <= set(ROWS)
    for name in PRESETS:
        cfg = get_preset(name)
        for row, (backbone, sets) in ROWS.items():
            assert backbone in ("dymoes", "dense"), row
            c = copy.deepcopy(cfg)
            for a in sets:
                apply_set(c, a)
                path, raw = a.split("=", 1)
                section, field = path.split(".")
                try:
                    want = json.loads(raw)
                except json.JSONDecodeError:
                    want = raw
                assert getattr(c.learners[section], field) == want, (name, row, a)
    assert field_path(LiMoDEConfig, "rank") == "limode.rank" and field_path(RunConfig, "seeds") == "seeds"
    assert field_path(DyMoESConfig, "routing") == "dymoes.routing"
    with pytest.raises(AttributeError, match="no config field 'rnak'"):
        field_path(LiMoDEConfig, "rnak")
    with pytest.raises(ValueError, match="more than one section"):
        field_path(TrainConfig, "lr")
