"""torchrun DDP pre-training (gloo, 2 CPU processes) against one process at the same global batch."""
import json
import os
import subprocess
import sys

import pytest
import torch
from safetensors.torch import load_file


def _pretrain(cmd_prefix, out, data_dir):
    args = ["pretrain", "--preset", "smoke", "--backbone", "dymoes", "--out", str(out), "--data-dir", str(data_dir),
            "--set", "policy.dropout=0", "--set", "pretrain.batch_size=16", "--set", "pretrain.epochs=3"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    r = subprocess.run([*cmd_prefix, *args], env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    epochs = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    return [e for e in epochs if e["event"] == "pretrain_epoch"], r.stdout


def test_torchrun_two_ranks_match_one_process(tmp_path):
    data = tmp_path / "demos"  # recorded once, read by both (a --data-dir is never written into)
    r = subprocess.run([sys.executable, "-m", "limode", "demos", "--preset", "smoke", "--tasks", "reach-v3,drawer-close-v3",
                        "--demos-per-task", "10", "--out", str(data)], env={**os.environ, "MUJOCO_GL": "egl"},
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    one, _ = _pretrain([sys.executable, "-m", "limode"], tmp_path / "one", data)
    two, out = _pretrain([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                          "29517", "-m", "limode"], tmp_path / "two", data)
    assert "on 2 ranks" in out and out.count("pre-trained") == 1  # rank 0 alone reports and saves
    assert len(one) == len(two) == 3 and all(e["ranks"] == 2 for e in two)
    for a, b in zip(one, two):
        assert a["steps"] == b["steps"]
        assert b["nll"] == pytest.approx(a["nll"], rel=1e-4, abs=1e-4)
    w1 = load_file(str(tmp_path / "one" / "pretrain" / "dymoes-seed0" / "model.safetensors"))
    w2 = load_file(str(tmp_path / "two" / "pretrain" / "dymoes-seed0" / "model.safetensors"))
    assert w1.keys() == w2.keys()
    C = 32  # the smoke policy's width
    for k in w1:
        a, b = w1[k], w2[k]
        if k.endswith("attn.qkv.bias"):
            # the key bias gets an analytically zero gradient (softmax ignores a shift shared by all
            # keys), so its float-noise gradient differs between one and two processes and Adam's
            # normalisation turns either noise into lr-sized steps: compare the query and value biases
            a, b = torch.cat([a[:C], a[2 * C:]]), torch.cat([b[:C], b[2 * C:]])
        torch.testing.assert_close(b, a, rtol=1e-3, atol=1e-4, msg=k)


def test_other_commands_refuse_to_run_under_torchrun(monkeypatch, capsys):
    from limode.cli import main

    monkeypatch.setenv("WORLD_SIZE", "2")
    assert main(["run", "--preset", "smoke", "--out", "/nonexistent/never"]) == 2
    assert "only `limode pretrain` runs data-parallel" in capsys.readouterr().err
