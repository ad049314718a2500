"""Typed configuration: `--set` and config files are checked against the fields' types and ranges
before any work starts, through the real CLI and the real training loop."""
import json

import pytest
import torch

from limode.cli import main
from limode.config import PRESETS, RunConfig, apply_set, get_preset


def test_every_preset_round_trips_through_its_dict():
    from limode.config import preset_benchmark

    for name in PRESETS:
        cfg = get_preset(name)
        assert RunConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg, name
        assert preset_benchmark(name) == cfg.benchmark, name  # what `limode eval` checks before building it


def test_set_converts_text_to_the_fields_types():
    cfg = get_preset("smoke")
    for a in ("limode.replay=False", "base_tasks=push-v3", "seeds=0,1,2", "lifelong.lr=3e-4",
              "policy.moe=none", "data.data_dir=1e-3", "eval.max_steps=none", "dymoes.ranks=[4,8]",
              "tail.scopes=transformer,head"):
        apply_set(cfg, a)
    assert cfg.learners["limode"].replay is False  # not the truthy string 'False'
    assert cfg.base_tasks == ("push-v3",)  # not split into characters
    assert cfg.seeds == (0, 1, 2) and cfg.lifelong.lr == 3e-4 and cfg.policy.moe is None
    assert cfg.data.data_dir == "1e-3"  # a text field keeps its text
    assert cfg.eval.max_steps is None and cfg.dymoes.ranks == (4, 8)
    assert cfg.learners["tail"].scopes == ("transformer", "head")
    for a in ("limode.replay=1", "seeds=3", 'policy.clip="tiny"', "eval.max_steps_factor=0",
              "lifelong.grad_clip=Infinity"):
        apply_set(cfg, a)
    assert cfg.learners["limode"].replay is True and cfg.seeds == (3,) and cfg.policy.clip == "tiny"
    assert cfg.eval.max_steps_factor == 0 and cfg.lifelong.grad_clip == float("inf")
    import numpy as np

    assert RunConfig(seeds=range(2)).seeds == (0, 1) and RunConfig(seeds=[np.int64(4)]).seeds == (4,)


@pytest.mark.parametrize("assignment,message", [
    ("dymoes.top_k=two", "DyMoESConfig.top_k: expected an integer, got 'two'"),
    ("lifelong.epochs=abc", "TrainConfig.epochs: expected an integer"),
    ("lifelong.epochs=2.5", "TrainConfig.epochs: expected an integer, got 2.5"),
    ("lifelong.epochs=true", "TrainConfig.epochs: expected an integer, got True"),
    ("lifelong.lr=fast", "TrainConfig.lr: expected a number"),
    ("lifelong.lr=nan", "TrainConfig.lr must be a finite number > 0"),
    ("lifelong.max_steps_per_epoch=0", "TrainConfig.max_steps_per_epoch must be >= 1"),
    ("limode.replay=maybe", "LiMoDEConfig.replay: expected true or false"),
    ("er.memories_per_task=0", "ERConfig.memories_per_task must be >= 1"),
    ("tail.targets=qkv,mlp", "TAILConfig.targets: unknown ['mlp']"),
    ("nolearner.rank=4", "'nolearner' is not a config section"),
    ("eval.episodes=-1", "EvalConfig.episodes must be >= 1"),
    ("threads=0", "RunConfig.threads must be >= 1"),
])
def test_bad_set_values_fail_before_any_work_naming_the_field(tmp_path, capsys, assignment, message):
    out = tmp_path / "r"
    assert main(["run", "--preset", "smoke", "--set", assignment, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"--set {assignment}" in err and message in err
    assert not out.exists()


def test_a_bad_set_leaves_the_config_unchanged():
    cfg = get_preset("smoke")
    with pytest.raises(ValueError):
        apply_set(cfg, "lifelong.epochs=abc")
    assert cfg == get_preset("smoke")


def test_flags_of_zero_are_not_ignored(tmp_path, capsys):
    assert main(["run", "--preset", "smoke", "--episodes", "0", "--out", str(tmp_path / "r")]) == 2
    assert "EvalConfig.episodes must be >= 1, got 0" in capsys.readouterr().err


def test_a_hand_edited_config_file_of_the_wrong_type_is_refused_naming_the_field():
    d = get_preset("smoke").to_dict()
    d["lifelong"]["epochs"] = "ten"
    with pytest.raises(ValueError, match="TrainConfig.epochs: expected an integer, got 'ten'"):
        RunConfig.from_dict(d)
    d = get_preset("smoke").to_dict()
    d["eval"]["episodes"] = -1
    with pytest.raises(ValueError, match="EvalConfig.episodes must be >= 1"):
        RunConfig.from_dict(d)


def test_diverged_pretraining_stops_with_a_message_and_writes_no_checkpoint(tmp_path, capsys):
    out = tmp_path / "p"
    code = main(["pretrain", "--preset", "smoke", "--set", "pretrain.lr=1e12", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert "pretrain dymoes seed 0, step" in err and "is nan" in err and "no checkpoint written" in err
    assert not list(out.rglob("model.safetensors"))


def test_diverged_lifelong_training_stops_before_the_weights_change():
    from limode.learners import make_learner
    from limode.policy import Policy
    from limode.utils import NonFiniteLoss

    cfg = get_preset("smoke")
    cfg.lifelong.lr = 1e12
    pol = Policy(cfg.policy, {"proprio": (4,), "object": (35,)}, 4, 2)
    learner = make_learner("seqft", pol, cfg)
    learner.start_task(0)
    batch = {"obs": {"proprio": torch.randn(4, 4, 4), "object": torch.randn(4, 4, 35)}, "lang": torch.eye(2)[[0, 0, 1, 1]],
             "actions": torch.rand(4, 4, 4) * 2 - 1, "valid": torch.ones(4, 4, dtype=torch.bool)}
    with pytest.raises(NonFiniteLoss):
        for _ in range(20):
            learner.observe(batch)
    assert all(torch.isfinite(p).all() for p in pol.parameters())  # the step that would write NaN did not run


def test_a_results_file_from_before_learner_sections_still_loads():
    """Configs written when LiMoDE/TAIL shared `experts` and ER's knob sat on the run config."""
    from pathlib import Path

    d = json.loads((Path(__file__).parent.parent / "results" / "evidence-b1d1718.json").read_text())["config"]
    assert "experts" in d and "er_memories_per_task" in d
    cfg = RunConfig.from_dict(d)
    want = get_preset("evidence")
    # settings that did not exist then take the values that reproduce that run
    want.learners["limode"].post_replay_epochs, want.learners["er"].memory = 0, "random"
    want.learners["limode"].replay_tokens = 256
    assert cfg == want
    assert cfg.learners["limode"].replay_epochs == 16 and cfg.learners["er"].memories_per_task == 1000
    from limode.learners import LEARNERS

    # one section per learner that has settings (those the old file knew nothing of at their defaults)
    assert set(cfg.learners) == {n for n, c in LEARNERS.items() if c.Config is not None} >= {"limode", "tail", "er"}
    assert cfg.learners["ewc"] == LEARNERS["ewc"].Config()


def test_a_limode_plus_section_from_before_its_defaults_changed_reads_as_it_ran():
    """A results file of LiMoDE+ written before router_context, replay_anchor and expert_lr_ratio
    existed (d7e84e8) reads with the values that run had, not today's defaults; a section that
    names them keeps its own."""
    from pathlib import Path

    d = json.loads((Path(__file__).parent.parent / "results" / "evidence-limode_plus-d7e84e8.json").read_text())["config"]
    assert not {"router_context", "replay_anchor", "expert_lr_ratio"} & set(d["learners"]["limode_plus"])
    plus = RunConfig.from_dict(d).learners["limode_plus"]
    assert (plus.router_context, plus.replay_anchor, plus.expert_lr_ratio) == ("none", 0.0, 1.0)
    today = RunConfig().learners["limode_plus"]
    assert (today.router_context, today.replay_anchor, today.expert_lr_ratio) == ("instruction", 1.0, 4.0)
    d["learners"]["limode_plus"]["expert_lr_ratio"] = 4.0
    assert RunConfig.from_dict(d).learners["limode_plus"].expert_lr_ratio == 4.0


def test_lifelong_refuses_pre_training_settings_it_would_ignore(tmp_path, capsys):
    code = main(["lifelong", "--preset", "smoke", "--checkpoint", str(tmp_path / "ck"), "--set", "dymoes.top_k=3",
                 "--out", str(tmp_path / "out")])
    assert code == 2 and "do not apply to `limode lifelong`" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("argv, message", [
    (["run", "--seeds", "0,0"], "RunConfig.seeds names 0 more than once"),
    (["run", "--methods", "seqft,seqft"], "RunConfig.methods names seqft more than once"),
    (["run", "--methods", ","], "RunConfig.methods must name at least one method"),
    (["run", "--seeds", "-1"], "RunConfig.seeds must be non-negative integers"),
    (["run", "--seeds", "x"], "--seeds: expected comma-separated integers"),
    (["run", "--jobs", "0"], "RunConfig.jobs must be >= 1, got 0"),
    (["eval", "--checkpoint", "nowhere", "--max-steps", "0"], "argument --max-steps: must be >= 1, got 0"),
    (["serve", "nowhere", "--port", "70000"], "argument --port: must be in [0, 65535], got 70000"),
])
def test_arguments_that_would_change_an_experiment_are_refused_before_anything_is_written(tmp_path, capsys, argv, message):
    from limode.cli import main

    out = tmp_path / "run"
    argv = argv + (["--out", str(out)] if argv[0] == "run" else [])
    if argv[0] == "run":
        assert main(argv) == 2
        assert not out.exists()  # checked before the run directory is laid out
    else:
        with pytest.raises(SystemExit) as exit_info:  # argparse's usage error
            main(argv)
        assert exit_info.value.code == 2
    assert message in capsys.readouterr().err


def test_field_docs_read_the_fields_section_by_name():
    from dataclasses import dataclass

    from limode.typed import field_doc, field_docs

    @dataclass
    class Base:
        """A section.

        Fields:
            a: the first, on
                two lines.
            b / c: shared by two.

        Not an entry: ignored.
        """
        a: int = 1
        b: int = 2
        c: int = 3
        d: int = 4

    @dataclass
    class Child(Base):
        """Fields:
            c: its own.
        """

    assert field_docs(Base) == {"a": "the first, on two lines.", "b": "shared by two.", "c": "shared by two."}
    assert field_doc(Base, "a") == "the first, on two lines" and field_doc(Child, "c") == "its own"
    assert field_doc(Child, "b") == "shared by two"  # inherited
    with pytest.raises(ValueError, match="Base.d has no entry"):
        field_doc(Base, "d")
    with pytest.raises(ValueError, match="no field 'e'"):
        field_doc(Base, "e")


def test_every_field_flag_help_is_its_fields_docstring_entry():
    """A flag that sets one config field is documented once, in the field's docstring entry."""
    from limode.cli import parser
    from limode.cli.options import FIELD_FLAGS
    from limode.learners import available
    from limode.typed import field_doc

    commands = parser().parse_args(["run"]).commands
    seen = set()
    for cmd in ("run", "demos", "pretrain", "lifelong", "eval", "sweep"):
        for action in commands[cmd]._actions:
            for flag in set(action.option_strings) & set(FIELD_FLAGS):
                if (cmd, flag) == ("demos", "--episodes"):  # the deprecated name of --demos-per-task
                    assert action.dest == "n" and "deprecated" in action.help
                    continue
                cls, name = FIELD_FLAGS[flag]
                assert getattr(action, "config_field", None) == (cls, name), (cmd, flag)
                suffix = f"; of: {', '.join(available())}" if flag == "--methods" else ""
                assert action.help % {} == field_doc(cls, name) + suffix, (cmd, flag)
                seen.add(flag)
    assert seen == set(FIELD_FLAGS)


def test_demos_takes_demos_per_task_and_episodes_as_a_deprecated_name(capsys):
    from limode.cli import parser

    assert parser().parse_args(["demos"]).n == 20  # the default it always had
    assert parser().parse_args(["demos", "--demos-per-task", "3"]).n == 3
    assert capsys.readouterr().err == ""
    assert parser().parse_args(["demos", "--episodes", "4"]).n == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "deprecated" in err[0] and "--demos-per-task" in err[0]
    assert parser().parse_args(["run", "--episodes", "4"]).episodes == 4  # evaluation episodes, no note
    assert capsys.readouterr().err == ""


def test_action_noise_default_is_the_benchmarks_and_documented_as_it_is():
    """data.action_noise None (every preset) records with the benchmark's demo_action_noise, read
    through resolve_noise only; its docstring (and so `limode demos --action-noise`'s help) says which."""
    from limode.benchmarks import get_benchmark
    from limode.recording import resolve_noise
    from limode.sections import DataConfig
    from limode.typed import field_doc

    noise = {b: get_benchmark(b).demo_action_noise for b in ("metaworld", "libero")}
    assert noise["metaworld"] == noise["libero"] == 0.1
    assert f"{noise['libero']:g} on LIBERO and on Meta-World" in field_doc(DataConfig, "action_noise")
    for name in ("quick", "evidence"):
        cfg = get_preset(name)
        assert cfg.data.action_noise is None
        assert resolve_noise(get_benchmark(cfg.benchmark), cfg.data.action_noise) == 0.1
    assert resolve_noise(get_benchmark("metaworld"), 0) == 0.0


def test_every_lookup_by_name_is_one_registry_style():
    """Learners, presets, benchmarks and adapter kinds are all `limode.registry.Registry`s: the
    same decorator to add one, the same error naming the kind and the known names for a typo."""
    from limode.benchmarks import BENCHMARKS
    from limode.learners import LEARNERS
    from limode.moe import ADAPTERS
    from limode.registry import Registry

    for reg, kind, known in ((LEARNERS, "method", "limode"), (PRESETS, "preset", "quick"),
                             (BENCHMARKS, "benchmark", "metaworld"), (ADAPTERS, "adapter kind", "limoeam")):
        assert isinstance(reg, Registry) and known in reg and known in reg.names()
        with pytest.raises(ValueError, match=f"unknown {kind} 'nope'; available: .*{known}"):
            reg["nope"]
    assert PRESETS.info["libero-quick"]["benchmark"] == "libero"
    demo = Registry("thing")

    @demo.register("a")
    class A:
        pass

    with pytest.raises(ValueError, match="thing 'a' is registered twice"):
        demo.register("a")(int)
    demo.unregister("a")
    assert "a" not in demo and list(demo) == []
