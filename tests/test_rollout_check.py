"""A learner's own rollouts (`Learner.check`): LiMoDE+'s replay_keep="rollout" in a real run, on
check layouts that are neither the demos' nor the evaluation's; the run's checkpoint analysed."""
import json

import numpy as np

from limode.benchmarks import get_benchmark
from limode.cli import main
from limode.eval.evaluator import Evaluator


def test_check_layouts_are_neither_demonstrated_nor_evaluated():
    bench = get_benchmark("metaworld")
    ev = Evaluator(bench, episodes=20, max_steps=None, workers=1, obs_mode="state", image_size=32)
    task = "handle-press-v3"
    held, _ = ev.plan(task)
    check, _ = ev.plan(task, layouts="check", episodes=5)
    demo = {bench.demo_seed(task, i) for i in range(1000)}
    assert len(check) == 5 and len(set(check)) == 5
    assert not set(check) & set(held) and not set(check) & demo
    assert ev.plan(task, layouts="check", episodes=3)[0] == check[:3]  # the same layouts each time


def test_limode_plus_rollout_keep_rule_in_a_real_run(smoke_run, tmp_path):
    out = tmp_path / "run"
    assert main(["run", "--preset", "smoke", "--methods", "limode_plus", "--pretrained", str(smoke_run[0]),
                 "--set", "limode_plus.replay_keep=rollout", "--set", "limode_plus.replay_check_episodes=2",
                 "--set", "limode_plus.replay_check_every=1", "--out", str(out)]) == 0
    rec = json.loads((out / "results.json").read_text())["methods"]["limode_plus"]
    job = json.loads(next((out / "records").glob("limode_plus*")).read_text())
    job = job.get("record", job)
    report = job["router_drift"][1]["replay_check"]  # the second task: the first replay with two experts
    assert report["start"] in (0.0, 0.5, 1.0)
    kept_ok = [e for e in report["epochs"] if e["success"] >= report["start"]]
    epochs = [e["epoch"] for e in report["epochs"]]
    assert epochs == sorted(epochs) and all(1 <= e <= 10 for e in epochs)  # post_replay_epochs: 10
    assert all(e["success"] in (0.0, 0.5, 1.0) for e in report["epochs"])
    assert len(kept_ok) >= len(report["epochs"]) - 1  # no check after the first that fails
    assert job["check_s"] > 0
    assert len(rec["success_matrix"][0]) == 2
    # the routing analysis reads LiMoDE+'s default routers, which also route on the instruction
    assert main(["analyze", str(out / "limode_plus" / "seed0"), "--episodes", "1", "--max-steps", "8",
                 "--out", str(tmp_path / "analysis")]) == 0
    routing = json.loads((tmp_path / "analysis" / "routing.json").read_text())
    coef = np.asarray(routing["episodes_per_task"]["handle-press-v3"][0]["coef"][0])  # top-2: rows sum to 1
    assert coef.shape[1] == 2 and np.allclose(coef.sum(-1), 1, atol=1e-5)
