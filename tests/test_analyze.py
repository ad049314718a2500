"""`limode analyze` on a real LiMoDE checkpoint from the smoke run, rolled out on Meta-World."""
from __future__ import annotations

import json

import numpy as np
import pytest

from limode.tools.analyze import phases
from limode.cli import main


@pytest.fixture(scope="module")
def run(smoke_run):
    return smoke_run[0]  # `limode run --preset smoke` (conftest.py); analyze writes to its own --out


def test_phases_follow_the_gripper_command():
    assert phases([-1, -0.5, 0.2, 0.9, -0.1, -1]) == [0, 0, 1, 1, 2, 2]


def test_analyze_a_limode_checkpoint(run, tmp_path, capsys):
    ck = run / "limode" / "seed0"
    out = tmp_path / "a"
    assert main(["analyze", str(ck), "--episodes", "2", "--max-steps", "12", "--out", str(out)]) == 0
    assert "Pearson r" in capsys.readouterr().out
    rec = json.loads((out / "routing.json").read_text())
    assert rec["tasks"] == ["handle-press-v3", "coffee-button-v3"]
    n_exp = 4  # the smoke preset's DyMoES ranks (4, 8, 16, 32)
    for task, eps in rec["episodes_per_task"].items():
        assert len(eps) == 2
        for e in eps:
            T = len(e["K"])
            assert 1 <= T <= 12 and len(e["sigma_M"]) == len(e["dyn"]) == len(e["gripper"]) == T
            assert all(0 < m < 1 for m in e["sigma_M"])
            K = np.asarray(e["K"])
            assert ((0 <= K) & (K <= n_exp)).all()
            # K is the number of experts whose pre-sign score is positive (averaged over layers)
            assert np.allclose(np.asarray(e["active"]).sum(-1), K)
            coef = np.asarray(e["coef"][0])  # LiMoEAM top-2 softmax: each token's coefficients sum to 1
            assert coef.shape[1] == 2 and np.allclose(coef.sum(-1), 1, atol=1e-5)
        summ = rec["summary"]["tasks"][task]
        assert set(summ["K_per_phase"]) and len(summ["coef_per_expert"]) == 2
    for f in ("threshold", "activation", "phase_scores", "k_vs_dynamics", "coefficients"):
        assert (out / f"{f}.png").read_bytes()[:4] == b"\x89PNG"


def test_analyze_a_dymoes_backbone_and_refuse_a_dense_one(run, tmp_path, capsys):
    out = tmp_path / "b"
    assert main(["analyze", str(run / "pretrain" / "dymoes-seed0"), "--task", "reach-v3", "--episodes", "1",
                 "--max-steps", "8", "--out", str(out)]) == 0
    rec = json.loads((out / "routing.json").read_text())
    assert "coef_per_expert" not in rec["summary"]["tasks"]["reach-v3"] and not (out / "coefficients.png").exists()
    from limode.benchmarks import get_benchmark
    from limode.checkpoint import save_checkpoint
    from limode.config import get_preset
    from limode.engine.pretrain import make_policy

    save_checkpoint(make_policy(get_preset("smoke"), get_benchmark("metaworld"), "dense"), tmp_path / "dense",
                    benchmark="metaworld", tasks=["reach-v3"])
    capsys.readouterr()
    assert main(["analyze", str(tmp_path / "dense"), "--episodes", "1"]) == 2
    assert "nothing routes" in capsys.readouterr().err
