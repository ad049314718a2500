"""Checkpoints, bad input and the `smoke` preset end to end, through the real CLI."""
import json

import numpy as np
import pytest
import torch

from limode.checkpoint import load_checkpoint, save_checkpoint
from limode.cli import main
from limode.config import DyMoESConfig, PolicyConfig, RunConfig, get_preset
from limode.learners import make_learner
from limode.policy import Policy

SHAPES = {"proprio": (4,), "object": (35,)}


def _obs():
    torch.manual_seed(1)
    return {k: torch.randn(2, 3, *s) for k, s in SHAPES.items()}, torch.eye(3)[:2]


def test_checkpoint_round_trip_with_lifelong_experts(tmp_path):
    pcfg = PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot", moe=DyMoESConfig())
    learner = make_learner("limode", Policy(pcfg, SHAPES, 4, 3), RunConfig(policy=pcfg))
    for k in range(3):
        learner.start_task(k)
    with torch.no_grad():
        for b in learner.banks:
            b.B_old.normal_()
            b.B_new.normal_()
    learner.policy.eval()
    save_checkpoint(learner.policy, tmp_path / "ck", learner.adapter_spec(), tasks=["a", "b", "c"])
    policy, spec = load_checkpoint(tmp_path / "ck")
    obs, lang = _obs()
    torch.testing.assert_close(policy.select_action(obs, lang), learner.policy.select_action(obs, lang))
    assert spec["adapters"]["n_experts"] == 3
    with pytest.raises(ValueError, match="obs_shapes"):
        load_checkpoint(tmp_path / "ck", expect={"obs_shapes": {"proprio": (4,), "object": (30,)}})
    (tmp_path / "ck" / "model.safetensors").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="model.safetensors"):
        load_checkpoint(tmp_path / "ck")


def test_checkpoint_from_another_config_is_refused(tmp_path):
    a = Policy(PolicyConfig(embed_dim=16, n_layers=2, n_heads=2, history=3, language="onehot"), SHAPES, 4, 3)
    save_checkpoint(a, tmp_path / "ck")
    spec = json.loads((tmp_path / "ck" / "config.json").read_text())
    spec["policy"]["embed_dim"] = 32
    (tmp_path / "ck" / "config.json").write_text(json.dumps(spec))
    with pytest.raises(ValueError, match="does not match"):
        load_checkpoint(tmp_path / "ck")


def test_a_checkpoint_with_non_finite_weights_is_refused(tmp_path, capsys):
    from limode.benchmarks import get_benchmark
    from limode.engine.pretrain import make_policy

    cfg = get_preset("smoke")
    pol = make_policy(cfg, get_benchmark("metaworld"), "dense")
    with torch.no_grad():
        pol.head.logit.bias[0] = float("nan")
    save_checkpoint(pol, tmp_path / "ck", benchmark="metaworld", tasks=list(cfg.lifelong_tasks))
    with pytest.raises(ValueError, match="NaN or inf.*head.logit.bias"):
        load_checkpoint(tmp_path / "ck")
    assert main(["eval", "--checkpoint", str(tmp_path / "ck"), "--preset", "smoke", "--episodes", "1"]) == 2
    assert "diverged checkpoint is not loaded" in capsys.readouterr().err


def test_eval_names_an_unknown_task_on_a_one_hot_checkpoint(tmp_path, capsys):
    from limode.benchmarks import get_benchmark
    from limode.engine.pretrain import make_policy

    cfg = get_preset("smoke")  # language="onehot"
    save_checkpoint(make_policy(cfg, get_benchmark("metaworld"), "dense"), tmp_path / "ck", benchmark="metaworld")
    assert main(["eval", "--checkpoint", str(tmp_path / "ck"), "--preset", "smoke", "--tasks", "hammer-v2"]) == 2
    err = capsys.readouterr().err
    assert "unknown Meta-World task 'hammer-v2'" in err and "hammer-v3" in err


def test_eval_refuses_a_preset_of_another_benchmark(tmp_path, capsys):
    """`limode eval --preset libero-quick` on a Meta-World checkpoint: one line naming both
    benchmarks, exit 2, before anything of LIBERO is imported (here LIBERO cannot be: a `libero`
    package that raises on import shadows it); without --preset the checkpoint's own is used."""
    import os
    import subprocess
    import sys

    from limode.benchmarks import get_benchmark
    from limode.engine.pretrain import make_policy

    cfg = get_preset("smoke")
    ck = save_checkpoint(make_policy(cfg, get_benchmark("metaworld"), "dense"), tmp_path / "ck",
                         benchmark="metaworld", tasks=list(cfg.lifelong_tasks[:1]))
    (tmp_path / "shadow" / "libero").mkdir(parents=True)
    (tmp_path / "shadow" / "libero" / "__init__.py").write_text("raise ImportError('LIBERO is hidden by this test')\n")
    env = {**os.environ, "MUJOCO_GL": "egl",
           "PYTHONPATH": os.pathsep.join([str(tmp_path / "shadow"), os.environ.get("PYTHONPATH", "")])}
    before = {p.name: p.read_bytes() for p in ck.iterdir()}

    def run(*args):
        return subprocess.run([sys.executable, "-W", "ignore", "-m", "limode", "eval", "--checkpoint", str(ck),
                               "--episodes", "1", "--max-steps", "2", *args], capture_output=True, text=True,
                              env=env, timeout=300)

    def mismatch(flag: str) -> str:
        return (f"limode eval: error: benchmark mismatch: {ck / 'config.json'} says 'metaworld', but {flag} is for "
                f"'libero'; give a metaworld preset, or leave {flag.split()[0]} out (then metaworld is used)")

    r = run("--preset", "libero-quick")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr[-2000:]
    assert r.stderr.strip().splitlines() == [mismatch("--preset libero-quick")], r.stderr
    r = run()  # the checkpoint's benchmark, Meta-World (LIBERO still hidden)
    assert r.returncode == 0 and "mean success" in r.stdout, r.stderr[-2000:]
    # the benchmark set by hand: the same check (in process, to save a start)
    assert main(["eval", "--checkpoint", str(ck), "--set", "benchmark=libero", "--episodes", "1"]) == 2
    assert capsys.readouterr().err.strip().splitlines() == [mismatch("--set benchmark=libero")]
    assert {p.name: p.read_bytes() for p in ck.iterdir()} == before


def test_cli_rejects_bad_names(tmp_path, capsys):
    assert main(["run", "--preset", "smoke", "--methods", "limode,nope", "--out", str(tmp_path / "r")]) == 2
    assert "unknown method 'nope'" in capsys.readouterr().err
    assert main(["demos", "--tasks", "push-v2", "--out", str(tmp_path / "d")]) == 2
    assert "unknown Meta-World task 'push-v2'" in capsys.readouterr().err
    assert main(["run", "--preset", "smoke", "--set", "dymoes.routing=nope", "--out", str(tmp_path / "r")]) == 2
    assert not (tmp_path / "r").exists()  # nothing written on bad input


def test_smoke_run_end_to_end(smoke_run, tmp_path):
    out, table = smoke_run  # `limode run --preset smoke --out DIR` (conftest.py) and what it printed
    header = next(line for line in table.splitlines() if "FWT" in line)
    assert "limode" in table and all(c in header.split() for c in ("NBT", "NBT@sel", "final", "AUC", "drop"))
    res = json.loads((out / "results.json").read_text())
    assert res["benchmark"] == "metaworld" and res["preset"] == "smoke" and res["seeds"] == [0]
    import os

    import limode

    assert res["provenance"]["limode"] == limode.__version__ and res["provenance"]["torch"] == torch.__version__
    # the machine's part of a float trajectory: which CPU and which torch kernels
    assert res["provenance"]["cpu"] and res["provenance"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    mask = os.umask(0)
    os.umask(mask)
    assert os.stat(out / "results.json").st_mode & 0o777 == 0o666 & ~mask  # not mkstemp's 0600
    assert RunConfig.from_dict(res["config"]) == get_preset("smoke")  # the run is reproducible from its file
    assert set(res["methods"]) == {"limode", "seqft", "er", "tail", "multitask"}
    for name, rec in res["methods"].items():
        S = rec["success_matrix"]
        assert len(S) == 2 and S[0][1] is None and S[1][0] is not None
        assert len(rec["curves"]) == 2 and len(rec["curves"][0]) == 3  # epoch 0, 4, 8
        held = [np.array(c, float) for c in rec["curves"]]  # LIBERO: held at its best from the best evaluation on
        for h in held:
            h[h.argmax():] = h.max()
        fwt = np.mean([h.mean() for h in held])
        nbt = np.mean([np.mean([S[k][k] - S[t][k] for t in range(k + 1, 2)]) if k < 1 else 0.0 for k in range(2)])
        auc = np.mean([(held[k].mean() + sum(S[t][k] for t in range(k + 1, 2))) / (2 - k) for k in range(2)])
        sel = [max(c) for c in rec["curves"]]
        final = np.mean(S[1])
        nbt_sel = np.mean([sel[0] - S[1][0], 0.0])
        drop = max(0.0, sel[0] - S[0][0], sel[1] - S[1][1])
        assert rec["metrics"] == pytest.approx({"fwt": fwt, "nbt": nbt, "auc": auc, "final": final,
                                                "nbt_selected": nbt_sel, "replay_drop": drop})
        # the printed row carries them (one seed: no ±)
        row = next(line.split() for line in table.splitlines() if line.split()[:1] == [name])
        assert row[1:7] == [f"{v:.3f}" for v in (fwt, nbt, nbt_sel, final, auc, drop)]
        # LIBERO's checkpoint rule: the first evaluation of a curve's maximum is kept
        assert rec["selected"] == [max(c) for c in rec["curves"]]
        assert rec["selected_epoch"] == [[c.index(max(c)) for c in rec["curves"]]]
        assert rec["eval_epochs"] == [0, 4, 8]
        # the diagonal is the selected checkpoint's success where end_task left the weights as
        # they are (memories; tests/test_learners.py checks it tensor by tensor), so S[k][k] is
        # not measured twice (rollouts are seeded); LiMoDE's after-task replay moves its routers
        if name != "limode":
            assert [S[k][k] for k in range(2)] == rec["selected"]
        assert (out / f"heatmap_{name}.png").read_bytes()[:4] == b"\x89PNG"
        assert rec["trainable_params"] <= rec["total_params"]
    # the preset's budget learns: some method reaches success on a task it started at 0 on, so the
    # checks above compare success rates, not zeros
    assert any(c[0] == 0 and max(c) > 0 for rec in res["methods"].values() for c in rec["curves"])
    assert len(res["methods"]["limode"]["replay_bytes_per_task"]) == 2
    assert res["config"]["learners"]["limode"]["post_replay_epochs"] == 10  # the paper's after-task replay
    assert res["config"]["learners"]["er"]["memory"] == "first"  # LIBERO's ER memory
    drift = res["methods"]["limode"]["per_seed"][0]["router_drift"]
    assert [len(d["coef_dist"]) for d in drift] == [1, 2] and all(0 <= v <= 1 for d in drift for v in d["own_in_topk"])
    assert res["methods"]["tail"]["per_seed"][0]["router_drift"] is None
    for rec in res["methods"].values():  # where a method's time went
        p = rec["per_seed"][0]
        assert p["train_s"] > 0 and p["eval_s"] > 0 and p["train_s"] + p["eval_s"] <= p["wall_s"] + 0.2
    assert res["methods"]["tail"]["trainable_params"] < res["methods"]["seqft"]["trainable_params"]
    # the stage commands work on the run's own checkpoints
    ck = out / "limode" / "seed0"
    assert main(["eval", "--checkpoint", str(ck), "--preset", "smoke", "--episodes", "2",
                 "--json", str(tmp_path / "ev.json")]) == 0
    ev = json.loads((tmp_path / "ev.json").read_text())
    assert set(ev["success"]) == set(res["methods"]["limode"]["tasks"])
    assert all(0.0 <= v <= 1.0 for v in ev["success"].values())
    assert not list(out.rglob(".*tmp"))


def test_parallel_jobs_give_the_results_of_a_one_thread_run(tmp_path):
    """--jobs N runs every (seed, method) in its own 1-thread process: the same weights and
    results as a sequential run with 1 thread and in-process evaluation."""
    from safetensors.torch import load_file

    common = ["run", "--preset", "smoke", "--methods", "limode,tail", "--set", "baseline_backbone=dense"]
    assert main(common + ["--jobs", "2", "--out", str(tmp_path / "par")]) == 0
    assert main(common + ["--jobs", "1", "--threads", "1", "--workers", "1", "--out", str(tmp_path / "seq")]) == 0
    par, seq = (json.loads((tmp_path / d / "results.json").read_text()) for d in ("par", "seq"))
    for m in ("limode", "tail"):
        for key in ("success_matrix", "curves", "selected", "metrics"):
            assert par["methods"][m][key] == seq["methods"][m][key]
        a, b = (load_file(tmp_path / d / m / "seed0" / "model.safetensors") for d in ("par", "seq"))
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(a[k], b[k], rtol=0, atol=0, msg=f"{m}: {k} differs")
    assert (tmp_path / "par" / "pretrain" / "dense-seed0").is_dir()


def test_a_learner_whose_end_task_changes_the_weights_gets_its_diagonal_re_measured(tmp_path):
    """The diagonal S[k][k] reuses the selected checkpoint's success only when end_task left the
    weights as they were; otherwise it is measured again, on the changed policy."""
    from limode.benchmarks import get_benchmark
    from limode.eval.evaluator import Evaluator
    from limode.learners import LEARNERS, register
    from limode.learners.seqft import SeqFT
    from limode.engine.demos import prepare_demos
    from limode.engine.pretrain import make_policy
    from limode.engine.run import lifelong

    calls = []

    class Counting(Evaluator):
        def evaluate(self, policy, task, lang, max_steps=None):
            calls.append(task)
            return super().evaluate(policy, task, lang, max_steps)

    @register("test-perturbing")
    class Perturbing(SeqFT):
        def end_task(self, k, data):
            with torch.no_grad():
                self.policy.head.logit.bias.add_(1.0)

    cfg = get_preset("smoke")
    cfg.eval.workers, cfg.eval.max_steps, cfg.lifelong.epochs = 1, 10, 1
    bench = get_benchmark(cfg.benchmark)
    ck = tmp_path / "ck"
    save_checkpoint(make_policy(cfg, bench, "dense"), ck)  # an untrained backbone is enough here
    life = prepare_demos(cfg, bench, cfg.lifelong_tasks)
    ev = Counting.from_config(bench, cfg)
    n_curve = 2 * len(life)  # epochs 0 and 1 of each task
    try:
        for method, diagonal_evals in (("seqft", 0), ("test-perturbing", len(life))):
            calls.clear()
            lifelong(cfg, bench, method, 0, ck, life, ev)
            off_diagonal = sum(range(len(life)))  # S[k][j], j < k
            assert len(calls) == n_curve + off_diagonal + diagonal_evals
    finally:
        ev.close()
        LEARNERS.unregister("test-perturbing")


def test_baselines_from_scratch_start_from_untrained_weights(tmp_path):
    """baseline_backbone=scratch (LIBERO's published baseline rows): the baselines' backbone is the
    seeded initial policy, not trained on the base tasks; LiMoDE keeps its pre-trained DyMoES."""
    from limode.benchmarks import get_benchmark
    from limode.engine.pretrain import make_policy
    from limode.utils import seed_everything

    out = tmp_path / "r"
    assert main(["run", "--preset", "smoke", "--methods", "seqft,limode", "--set", "baseline_backbone=scratch",
                 "--set", "lifelong.epochs=1", "--set", "limode.probe_forgetting=true", "--workers", "1",
                 "--out", str(out)]) == 0
    cfg = get_preset("smoke")
    seed_everything(0)
    fresh = make_policy(cfg, get_benchmark("metaworld"), "scratch").state_dict()
    scratch, spec = load_checkpoint(out / "pretrain" / "scratch-seed0")
    assert spec["backbone"] == "scratch" and (out / "pretrain" / "dymoes-seed0").is_dir()
    for name, t in scratch.state_dict().items():
        if not name.startswith(("mean_", "std_")):  # input normalisation: the base tasks' statistics
            assert torch.equal(t, fresh[name]), name
    res = json.loads((out / "results.json").read_text())
    assert set(res["methods"]) == {"seqft", "limode"}
    probes = res["methods"]["limode"]["per_seed"][0]["probes"]  # the forgetting probe after task 2
    assert [p["after_task"] for p in probes] == [1] and probes[0]["old"][0]["task"] == 0
    assert {"success", "later_experts_out", "group_restored", "input_drift"} <= set(probes[0]["old"][0])


def test_checkpoint_files_get_the_mode_of_a_plainly_created_file(tmp_path):
    import os

    pcfg = PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=3, language="onehot")
    save_checkpoint(Policy(pcfg, SHAPES, 4, 3), tmp_path / "ck")
    mask = os.umask(0)
    os.umask(mask)
    for name in ("model.safetensors", "config.json"):
        assert os.stat(tmp_path / "ck" / name).st_mode & 0o777 == 0o666 & ~mask, name


def test_bad_input_is_refused_before_a_run_directory_is_laid_out(smoke_run, tmp_path, capsys):
    """A task name, a --data-dir, a benchmark or a checkpoint that cannot serve the run is refused
    before anything is written, so the same --out works once the command is fixed."""
    empty = tmp_path / "empty"
    empty.mkdir()
    ckpt = smoke_run[0] / "pretrain" / "dymoes-seed0"  # made with the smoke preset's one-hot instructions
    cases = [(["run", "--preset", "smoke", "--set", 'lifelong_tasks=["reach-v9"]'], "did you mean reach-v3"),
             (["run", "--preset", "smoke", "--data-dir", str(empty)], "holds no hdf5 demo files"),
             (["lifelong", "--checkpoint", str(ckpt), "--method", "limode"], "lang_dim is"),  # --preset forgotten
             (["lifelong", "--preset", "smoke", "--checkpoint", str(ckpt), "--method", "limode",
               "--set", "benchmark=metaword"], "unknown benchmark"),
             (["lifelong", "--preset", "smoke", "--checkpoint", str(ckpt), "--method", "limode",
               "--set", 'lifelong_tasks=["push-v9"]'], "unknown Meta-World task")]
    for i, (args, words) in enumerate(cases):
        out = tmp_path / f"out{i}"
        assert main(args + ["--out", str(out)]) == 2, args
        assert words in capsys.readouterr().err, args
        assert not out.exists(), args
    # a --json that names a directory: refused before any rollout
    assert main(["eval", "--checkpoint", str(ckpt), "--preset", "smoke", "--json", str(empty)]) == 2
    assert "is a directory" in capsys.readouterr().err


def test_pretrain_never_replaces_a_backbone(smoke_run, tmp_path, capsys):
    """`limode pretrain` into a run's directory is refused (its backbones are the run's); into a
    folder that holds the backbone already, the same settings reuse it as it is and other settings
    are refused, the file untouched."""
    import shutil

    assert main(["pretrain", "--preset", "smoke", "--out", str(smoke_run[0])]) == 2
    assert "holds a `limode run` run" in capsys.readouterr().err
    shutil.copytree(smoke_run[0] / "pretrain", tmp_path / "p" / "pretrain")
    weights = tmp_path / "p" / "pretrain" / "dymoes-seed0" / "model.safetensors"
    before = weights.read_bytes()
    assert main(["pretrain", "--preset", "smoke", "--out", str(tmp_path / "p")]) == 0
    assert "reused, not trained again" in capsys.readouterr().out
    assert main(["pretrain", "--preset", "smoke", "--set", "pretrain.lr=0.5", "--out", str(tmp_path / "p")]) == 2
    err = capsys.readouterr().err
    assert "pretrain is" in err and "not replaced" in err
    assert weights.read_bytes() == before and not list((tmp_path / "p" / "pretrain").glob(".*lock*"))
    # a backbone of fewer base tasks (`--tasks`) is no backbone of all of them
    base = get_preset("smoke").base_tasks
    assert main(["pretrain", "--preset", "smoke", "--tasks", base[0], "--out", str(tmp_path / "q")]) == 0
    capsys.readouterr()
    assert main(["pretrain", "--preset", "smoke", "--out", str(tmp_path / "q")]) == 2
    assert "tasks is" in capsys.readouterr().err
