"""`limode bench`: every model measured in one run, ratios against TAIL from the same run."""
import json

import pytest

from limode.cli import main
from limode.config import PolicyConfig, RunConfig


def test_bench_small_policy_writes_ratios(tmp_path):
    from limode.tools.bench import run_bench

    cfg = RunConfig(policy=PolicyConfig(embed_dim=32, n_layers=2, n_heads=2, history=4),
                    learners={"limode": {"rank": 4, "replay_tokens": 16}, "tail": {"rank": 4}})
    res = run_bench("small", repeats=3, warmup=1, cfg=cfg, throughput=False)
    assert set(res["models"]) == {"dense", "tail", "limode_stage1", "limode_stage2_1", "limode_stage2_5",
                                  "limode_stage2_10", "limode_stage2_30", "limode_stage2_100"}
    # cost against the tasks learned: one entry per expert count, times of the same models' rows
    sc = res["scaling"]
    assert [e["experts"] for e in sc] == [10, 30, 100]
    for e in sc:
        row = res["models"][f"limode_stage2_{e['experts']}"]
        assert e["control_step_ms"] == row["latency_ms"] and e["train_step_ms"] == row["train_step_ms"] > 0
    assert all(set(e["vs_10"]) == {"control_step", "train_step", "train_step_replay", "train_step_replay_split"}
               and min(e["vs_10"].values()) > 0 for e in sc)
    # L_RS replays replay_batch rows of every earlier task: the replay step costs more than the plain one
    # and more with more tasks stored (a difference far beyond timing noise at 9 / 29 / 99 tasks)
    assert all(e["replay_vs_plain"] > 1 for e in sc)
    assert sc[0]["train_step_replay_ms"] < sc[2]["train_step_replay_ms"]
    # split (replay_split), 99 earlier tasks share 256 rows instead of giving 256 each
    assert sc[2]["train_step_replay_split_ms"] < sc[2]["train_step_replay_ms"]
    assert sc[0]["model_mb"] < sc[1]["model_mb"] < sc[2]["model_mb"]
    m = res["models"]
    assert m["tail"]["trainable_params"] < m["dense"]["trainable_params"] == m["dense"]["total_params"]
    # the lifelong experts add parameters and FLOPs as they grow
    assert m["limode_stage2_1"]["total_params"] < m["limode_stage2_5"]["total_params"] < m["limode_stage2_10"]["total_params"]
    assert m["limode_stage2_1"]["flops_per_step"] < m["limode_stage2_10"]["flops_per_step"]
    assert all(len(r["latency_rounds_ms"]) == res["rounds"] for r in m.values())
    # (how the ratios are formed is tested with stand-in timers of known ratio below)
    assert 0 < res["replay_mb_per_task"] < 1
    # the frame cache: a control step encodes one frame, the no-cache path all T of them
    assert m["dense"]["flops_per_step"] < m["dense"]["flops_full_window"]


def test_bench_cli(tmp_path, capsys):
    out = tmp_path / "bench.json"
    # the smallest timing (one run per model, one round, batch 2, 2 evaluation episodes): the command's rows
    # and output are checked here, the timings' ratios by test_bench_small_policy_writes_ratios
    assert main(["bench", "--repeats", "1", "--rounds", "1", "--train-batch", "2", "--eval-episodes", "2",
                 "--experts", "2,12", "--eval-workers", "1,2", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "limode_stage2_10" in text and "episodes/s" in text and "samples/s" in text
    assert "12 experts: control step" in text and "against n = 2" in text  # the cost against tasks learned
    res = json.loads(out.read_text())
    assert [e["experts"] for e in res["scaling"]] == [2, 12]
    assert {"ratios_vs_tail", "replay_mb_per_task", "models", "data_loader", "eval_episodes_per_s"} <= set(res)
    assert res["provenance"]["cpu_capability"] and res["provenance"]["torch"]  # which machine and kernels timed it
    assert set(res["eval_episodes_per_s"]) == {"1", "2"}
    # quick stores every window (no cap): the memory of a 1,000-window task is reported, not zero
    assert res["replay_rows_per_task"] == 1000 and res["replay_mb_per_task"] > 1
    assert all(v > 0 for v in res["eval_episodes_per_s"].values())
    assert res["env_step"]["limode_ms"] > 0 and res["env_step"]["metaworld_ms"] > 0 and "env step" in text
    p = res["pool_start"]
    assert p["workers"] == 2 and p["spawn_s"] > 0 and p["fork_server_s"] > 0 and p["first_pool_s"] > 0
    assert "job workers ready" in text


def test_paper_preset_runs_on_a_tiny_random_clip():
    """The paper preset's code path (CLIP tower, adapters in its last layers, image frames) on a
    tiny CLIP; the output names the CLIP it used."""
    from limode.tools.bench import format_bench, run_bench

    res = run_bench("paper", repeats=1, warmup=1, clip="tiny", train_batch=1, rounds=1,
                    experts=(2, 3))  # timings unchecked here
    assert res["clip"] == "tiny" and res["clip_pretrained"] is False
    m = res["models"]
    assert m["tail"]["trainable_params"] < m["limode_stage2_10"]["trainable_params"] < m["dense"]["trainable_params"]
    # a control step encodes one frame; without the cache all 10 frames go through CLIP
    clip_frame = m["tail"]["flops_full_window"] - m["tail"]["flops_per_step"]
    assert clip_frame > 0
    assert "tiny (random init" in format_bench(res)


def test_interleaved_rounds_give_the_ratio_of_the_models_times(monkeypatch):
    """Two stand-in models that take 2 ms and 4 ms per control step and per training step, on a
    clock that only they advance: every round's ratio is 2, the medians are the models' times."""
    from types import SimpleNamespace

    from limode.tools import bench

    clock = [0.0]
    monkeypatch.setattr(bench, "time", SimpleNamespace(perf_counter=lambda: clock[0]))

    def model(ms):
        def run():
            clock[0] += ms / 1e3
        return {"control": run, "train": run, "sync": lambda: None}

    timed = bench.measure_interleaved({"a": model(2), "b": model(4)}, repeats=10, warmup=1, rounds=3)
    per = [b / a for a, b in zip(timed["a"]["latency_rounds_ms"], timed["b"]["latency_rounds_ms"])]
    assert per == pytest.approx([2.0] * 3)
    assert timed["b"]["train_rounds_ms"] == pytest.approx([4.0] * 3)
    assert timed["a"]["latency_rounds_ms"] == pytest.approx([2.0] * 3)


@pytest.mark.parametrize("flag", [["--experts", "1,10"], ["--experts", "10,,30"], ["--eval-workers", "0"]])
def test_bench_rejects_bad_counts_before_measuring(flag, capsys):
    with pytest.raises(SystemExit) as e:
        main(["bench", *flag])
    assert e.value.code == 2 and flag[0] in capsys.readouterr().err
