"""`limode serve` on loopback with real WebSocket clients: equal actions, concurrency, bad input."""
import threading
import urllib.request

import msgpack
import numpy as np
import pytest
import torch

from limode.benchmarks import get_benchmark
from limode.checkpoint import save_checkpoint
from limode.config import DyMoESConfig, PolicyConfig
from limode.policy.model import Policy
from limode.serve import Client, PolicyServer, ServeConfig, ServerError
from limode.serve.wire import packb, unpackb

BENCH = get_benchmark("metaworld")
SHAPES = BENCH.obs_shapes("state")
TASKS = ["hammer-v3", "push-wall-v3"]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    from limode.learners import make_learner
    from limode.config import RunConfig

    torch.manual_seed(0)
    cfg = RunConfig(policy=PolicyConfig(embed_dim=32, n_layers=2, n_heads=2, history=4, language="onehot",
                                        moe=DyMoESConfig(), dropout=0.0))
    learner = make_learner("limode", Policy(cfg.policy, SHAPES, 4, len(BENCH.tasks)), cfg)
    for k in range(2):
        learner.start_task(k)
    with torch.no_grad():
        for b in learner.banks:
            b.B_old.normal_(0, 0.1)
            b.B_new.normal_(0, 0.1)
    d = tmp_path_factory.mktemp("ckpt")
    save_checkpoint(learner.policy, d, learner.adapter_spec(), benchmark="metaworld", tasks=TASKS, method="limode")
    return d


@pytest.fixture(scope="module")
def server(checkpoint):
    s = PolicyServer(checkpoint, ServeConfig(port=0, max_message_bytes=1 << 16)).start()
    yield s
    s.stop()


def reference_actions(checkpoint, task, observations):
    """What `limode eval` computes in process: the window of cached frame tokens, first frame repeated."""
    from limode.checkpoint import load_checkpoint
    from limode.policy.language import task_embeddings

    policy, _ = load_checkpoint(checkpoint)
    policy.eval()
    lang = torch.from_numpy(task_embeddings(BENCH, [task], "onehot"))
    out, window = [], None
    with torch.no_grad():
        for o in observations:
            tok = policy.encode_frames({k: torch.from_numpy(v)[None] for k, v in o.items()}, lang)  # (1, n_tok, C)
            window = tok.unsqueeze(1).repeat(1, policy.cfg.history, 1, 1) if window is None else \
                torch.cat([window[:, 1:], tok.unsqueeze(1)], dim=1)
            out.append(policy.act_from_tokens(window)[0].numpy())
    return out


def env_observations(task, seed, n):
    env = BENCH.make_env(task)
    obs = [env.reset(seed)]
    rng = np.random.default_rng(seed)
    for _ in range(n - 1):
        obs.append(env.step(rng.uniform(-1, 1, 4))[0])
    env.close()
    return obs


def test_served_actions_equal_the_in_process_policy(server, checkpoint):
    obs = env_observations("hammer-v3", 3, 12)
    want = reference_actions(checkpoint, "hammer-v3", obs)
    with Client(server.url) as c:
        meta = c.metadata
        assert meta["needs_task_id"] is False and meta["history"] == 4 and meta["tasks"] == TASKS
        assert meta["obs"]["object"] == {"shape": [35], "dtype": "float32"}
        assert c.reset(task="hammer-v3")["task"] == "hammer-v3"
        for i, (o, w) in enumerate(zip(obs, want)):
            reply = c.infer(o)
            assert reply["step"] == i + 1 and reply["actions"].dtype == np.float32
            assert set(reply["server_timing"]) >= {"infer_ms", "queue_ms", "batch_size", "prev_total_ms"}
            np.testing.assert_allclose(reply["actions"], w, rtol=1e-5, atol=1e-6)
        c.reset()  # a new episode: the window starts again from its first frame
        np.testing.assert_allclose(c.act(obs[0]), want[0], rtol=1e-5, atol=1e-6)
        # plain lists instead of arrays (a client without numpy)
        c.reset()
        np.testing.assert_allclose(c.act({k: v.tolist() for k, v in obs[0].items()}), want[0], rtol=1e-5, atol=1e-6)
        # openpi's flat layout and the instruction as the prompt
        c.reset()
        flat = {**obs[0], "prompt": BENCH.instruction("hammer-v3")}
        np.testing.assert_allclose(c.request(flat)["actions"], want[0], rtol=1e-5, atol=1e-6)


def test_fifty_concurrent_clients_get_their_own_answers_in_batches(server, checkpoint):
    n, steps = 50, 6
    episodes = {i: (TASKS[i % 2], env_observations(TASKS[i % 2], 100 + i, steps)) for i in range(n)}
    want = {i: reference_actions(checkpoint, t, o) for i, (t, o) in episodes.items()}
    got, errors = {}, []
    barrier = threading.Barrier(n)
    before = dict(server.stats)

    def client(i):
        try:
            task, obs = episodes[i]
            with Client(server.url) as c:
                barrier.wait(30)
                got[i] = [c.act(o, task=task) for o in obs]
        except Exception as e:  # noqa: BLE001 (reported below)
            errors.append(repr(e))

    threads = [threading.Thread(target=client, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors
    for i in range(n):
        for a, w in zip(got[i], want[i]):
            np.testing.assert_allclose(a, w, rtol=1e-5, atol=1e-6)
    batches = server.stats["batches"] - before["batches"]
    assert server.stats["requests"] - before["requests"] == n * steps
    assert batches < n * steps and server.stats["max_batch_seen"] > 1  # concurrent requests shared forwards


def test_malformed_messages_get_structured_errors_and_the_server_keeps_answering(server, checkpoint):
    from websockets.sync.client import connect

    good = env_observations("hammer-v3", 5, 1)[0]
    want = reference_actions(checkpoint, "hammer-v3", [good])[0]
    bad_array = {"__ndarray__": True, "data": b"\x00" * 7, "dtype": "<f4", "shape": [35]}
    cases = [
        (b"\xc1\xff\x00garbage", "bad_message"),
        (packb([1, 2, 3]), "bad_message"),
        (packb({"obs": {"proprio": good["proprio"]}, "task": "hammer-v3"}), "missing_key"),
        (packb({"obs": {**good, "object": np.zeros(34, np.float32)}, "task": "hammer-v3"}), "bad_shape"),
        (packb({"obs": {**good, "object": np.zeros(35, np.int64)}, "task": "hammer-v3"}), "bad_dtype"),
        (packb({"obs": {**good, "object": np.full(35, np.nan, np.float32)}, "task": "hammer-v3"}), "non_finite"),
        # finite in float64, inf in float32: checked after the cast
        (packb({"obs": {**good, "object": np.full(35, 1e300)}, "task": "hammer-v3"}), "non_finite"),
        (msgpack.packb({"obs": {**{k: v.tolist() for k, v in good.items()}, "object": bad_array},
                        "task": "hammer-v3"}), "bad_message"),
        (packb({"obs": good, "task": "hammer-v2"}), "unknown_task"),
        (packb({"obs": good, "task": "x" * 50_000}), "unknown_task"),
        (packb({"obs": good, "prompt": "y" * 50_000}), "unknown_task"),
        (packb({"obs": good, "task": 7}), "bad_task"),
        (packb({"obs": good}), "missing_task"),
        (packb({"obs": "not a map", "task": "hammer-v3"}), "bad_observation"),
        (packb({"reset": [1, 2]}), "bad_message"),
        (packb({"obs": {**good, "object": [[1.0, 2.0]] * 35}, "task": "hammer-v3"}), "bad_shape"),
        ("a text frame", "bad_message"),
        # finite input the network turns into NaN: an error, and the history does not advance (the
        # good observation below is answered as a first frame)
        (packb({"obs": {**good, "object": np.full(35, 3e38, np.float32)}, "task": "hammer-v3"}), "non_finite_action"),
    ]
    with connect(server.url) as ws:
        unpackb(ws.recv())  # metadata
        for frame, code in cases:
            ws.send(frame)
            reply = unpackb(ws.recv())
            assert reply.get("error", {}).get("code") == code, (frame[:40], reply)
            assert "Traceback" not in reply["error"]["message"]
            assert len(reply["error"]["message"]) < 1000  # a client's 50 KB text is not echoed back whole
        ws.send(cases[3][0])
        err = unpackb(ws.recv())["error"]
        assert err["key"] == "object" and err["expected"]["shape"] == [35] and err["got"]["shape"] == [34]
        ws.send(packb({"obs": good, "task": "hammer-v3"}))  # the same connection still answers
        np.testing.assert_allclose(unpackb(ws.recv())["actions"], want, rtol=1e-5, atol=1e-6)
    with connect(server.url, max_size=None) as ws:  # a frame over the server's limit closes that connection
        unpackb(ws.recv())
        ws.send(b"\x00" * (1 << 17))
        with pytest.raises(Exception):
            ws.recv(timeout=10)
    with Client(server.url) as c:  # and the server is still up for everyone else
        np.testing.assert_allclose(c.act(good, task="hammer-v3"), want, rtol=1e-5, atol=1e-6)
    with urllib.request.urlopen(server.url.replace("ws://", "http://") + "/healthz", timeout=10) as r:
        assert r.status == 200


def test_connections_beyond_the_limit_are_refused(checkpoint):
    s = PolicyServer(checkpoint, ServeConfig(port=0, max_connections=2)).start()
    try:
        with Client(s.url), Client(s.url):
            with pytest.raises(ServerError, match="503"):
                Client(s.url)
        import time

        for _ in range(50):  # room again once the server has seen them leave
            try:
                with Client(s.url) as c:
                    assert c.metadata["tasks"] == TASKS
                break
            except ServerError:
                time.sleep(0.1)
        else:
            raise AssertionError("no room after the first clients left")
    finally:
        s.stop()


def test_api_key_is_checked_on_connect(checkpoint):
    s = PolicyServer(checkpoint, ServeConfig(port=0, api_key="s3cret", task="push-wall-v3")).start()
    try:
        for key in (None, "wrong"):
            with pytest.raises(ServerError, match="401"):
                Client(s.url, api_key=key)
        with Client(s.url, api_key="s3cret") as c:  # the server's --task serves a client that names none
            obs = env_observations("push-wall-v3", 1, 1)[0]
            np.testing.assert_allclose(c.act(obs), reference_actions(checkpoint, "push-wall-v3", [obs])[0],
                                       rtol=1e-5, atol=1e-6)
        with urllib.request.urlopen(s.url.replace("ws://", "http://") + "/healthz", timeout=10) as r:
            assert r.status == 200  # health checks need no key
    finally:
        s.stop()


def test_task_id_policies_say_when_the_task_is_missing_or_unknown(tmp_path):
    from limode.config import RunConfig
    from limode.learners import make_learner

    cfg = RunConfig(policy=PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=2, language="onehot"))
    learner = make_learner("tail", Policy(cfg.policy, SHAPES, 4, len(BENCH.tasks)), cfg)
    learner.start_task(0)
    save_checkpoint(learner.policy, tmp_path, learner.adapter_spec(), benchmark="metaworld", tasks=["hammer-v3"],
                    method="tail")
    s = PolicyServer(tmp_path, ServeConfig(port=0)).start()
    try:
        with Client(s.url) as c:
            assert c.metadata["needs_task_id"] is True
            obs = env_observations("hammer-v3", 0, 1)[0]
            with pytest.raises(ServerError, match="no task"):
                c.act(obs)
            with pytest.raises(ServerError, match="by task id"):
                c.act(obs, task="push-wall-v3")
            assert c.act(obs, task="hammer-v3").shape == (4,)
    finally:
        s.stop()


def test_eval_through_the_server_runs_the_same_episodes(server, checkpoint, tmp_path):
    """`limode eval --server` runs the episodes `limode eval --checkpoint` runs (same layouts, same
    cap; the served actions equal the in-process ones, as tested above) and reports alike."""
    import json

    from limode.cli import main

    args = ["--preset", "smoke", "--tasks", "hammer-v3", "--set", "eval.episodes=3", "--max-steps", "40"]
    assert main(["eval", "--server", server.url, "--json", str(tmp_path / "s.json"), *args]) == 0
    assert main(["eval", "--checkpoint", str(checkpoint), "--json", str(tmp_path / "c.json"), *args]) == 0
    served, local = (json.loads((tmp_path / f).read_text()) for f in ("s.json", "c.json"))
    assert served["success"] == local["success"] and served["server"] == server.url
    assert main(["eval", "--server", "ws://127.0.0.1:9", *args]) == 2  # nothing listening: a clear error


def test_bench_serve_reports_latency_and_throughput_per_client_count():
    from limode.tools.bench import format_serve, serve_bench

    res = serve_bench(clients=(1, 3), steps=4)
    assert set(res["clients"]) == {1, 3} and res["in_process_ms"] > 0
    for r in res["clients"].values():
        assert 0 < r["p50_ms"] <= r["p90_ms"] <= r["p99_ms"] and r["throughput_per_s"] > 0
        assert 1 <= r["mean_batch"] <= 3
    assert "p99 ms" in format_serve(res)


def test_packnet_is_served_with_each_tasks_own_network(tmp_path):
    """PackNet's checkpoint carries its task masks: the server runs task j with the weights of
    tasks 0..j (the learner's own per-task network), chosen by the task id."""
    from limode.config import RunConfig
    from limode.data import Demos, Episode
    from limode.data.dataset import WindowDataset
    from limode.learners import make_learner

    torch.manual_seed(0)
    cfg = RunConfig(policy=PolicyConfig(embed_dim=16, n_layers=1, n_heads=2, history=2, language="onehot",
                                        dropout=0.0))
    learner = make_learner("packnet", Policy(cfg.policy, SHAPES, 4, len(BENCH.tasks)), cfg)
    lang = np.eye(len(BENCH.tasks), dtype=np.float32)[[BENCH.tasks.index(t) for t in TASKS]]
    rng = np.random.default_rng(0)
    for k in range(2):
        ep = Episode(obs={"proprio": rng.normal(size=(20, 4)).astype(np.float32),
                          "object": rng.normal(size=(20, 35)).astype(np.float32)},
                     actions=rng.uniform(-0.9, 0.9, (20, 4)).astype(np.float32))
        data = WindowDataset([Demos(TASKS[k], BENCH.instruction(TASKS[k]), [ep])], lang[k:k + 1], 2, list(SHAPES))
        learner.start_task(k, data)
        for batch in data.epoch(8, np.random.default_rng(k)):
            learner.observe(batch)
        learner.end_task(k, data)
    save_checkpoint(learner.policy, tmp_path, learner.adapter_spec(), benchmark="metaworld", tasks=TASKS,
                    method="packnet")
    obs = env_observations("hammer-v3", 0, 1)[0]
    s = PolicyServer(tmp_path, ServeConfig(port=0)).start()
    try:
        with Client(s.url) as c:
            assert c.metadata["needs_task_id"] is True
            for j, task in enumerate(TASKS):
                c.reset(task=task)
                pol = learner.policy_for_task(j).eval()
                with torch.no_grad():
                    tok = pol.encode_frames({k: torch.from_numpy(v)[None] for k, v in obs.items()},
                                            torch.from_numpy(lang[j:j + 1]))
                    want = pol.act_from_tokens(tok.unsqueeze(1).repeat(1, 2, 1, 1))[0].numpy()
                np.testing.assert_allclose(c.act(obs), want, rtol=1e-5, atol=1e-6)
                if j == 0:  # task 0's network is not the full one (task 1's weights are masked out)
                    with torch.no_grad():
                        full = learner.policy.eval().act_from_tokens(tok.unsqueeze(1).repeat(1, 2, 1, 1))[0].numpy()
                    assert not np.allclose(full, want, atol=1e-6)
    finally:
        s.stop()


def test_an_abrupt_disconnect_is_one_info_line(server, caplog):
    import logging
    import time

    from websockets.sync.client import connect

    with caplog.at_level(logging.INFO, logger="limode.serve"):
        for _ in range(3):
            ws = connect(server.url)
            unpackb(ws.recv())
            ws.send(packb({"reset": True}))
            ws.socket.close()  # no close frame
        time.sleep(1.0)
    bad = [r for r in caplog.records if r.levelno >= logging.WARNING or r.exc_info]
    assert not bad, [r.getMessage() for r in bad]
    assert sum("disconnected" in r.getMessage() for r in caplog.records) >= 1


def test_the_log_lines_of_an_abrupt_disconnect_are_those_the_docs_name(server, caplog):
    """docs/usage.md: websockets' `connection open` / `connection closed` INFO lines for every
    connection, and one `limode.serve` INFO line for each client gone without a close frame."""
    import logging
    import re
    import time

    from websockets.sync.client import connect

    with caplog.at_level(logging.INFO):
        for _ in range(3):
            ws = connect(server.url)
            unpackb(ws.recv())  # the metadata; no request in flight
            ws.socket.close()  # no close frame
        time.sleep(1.0)
    lines = [(r.name, r.levelname, r.getMessage()) for r in caplog.records]
    assert lines.count(("websockets.server", "INFO", "connection open")) == 3, lines
    assert lines.count(("websockets.server", "INFO", "connection closed")) == 3, lines
    ours = [m for name, _, m in lines if name == "limode.serve"]
    assert len(ours) == 3 and all(re.fullmatch(r"client 127\.0\.0\.1:\d+ disconnected \(no close frame received or "
                                               r"sent\)", m) for m in ours), ours
    assert all(level == "INFO" for _, level, _ in lines) and not any(r.exc_info for r in caplog.records), lines


def test_sigterm_stops_the_server_like_ctrl_c(checkpoint):
    """A real `limode serve` process: on SIGTERM the client gets a close frame, the process says
    it stopped and exits 0."""
    import os
    import signal
    import subprocess
    import sys

    from websockets.exceptions import ConnectionClosedOK
    from websockets.sync.client import connect

    proc = subprocess.Popen([sys.executable, "-W", "ignore", "-m", "limode", "serve", str(checkpoint),
                             "--port", "0", "--task", "hammer-v3"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        line = proc.stdout.readline()
        assert "ws://" in line, line + proc.stderr.read()[-2000:]
        url = line.split(" on ", 1)[1].split(" ", 1)[0]
        good = env_observations("hammer-v3", 5, 1)[0]
        with connect(url) as ws:
            unpackb(ws.recv())
            ws.send(packb({"obs": good}))
            assert "actions" in unpackb(ws.recv())
            proc.send_signal(signal.SIGTERM)
            with pytest.raises(ConnectionClosedOK):
                ws.recv(timeout=30)
        assert proc.wait(30) == 0
        err = proc.stderr.read()
        assert "stopped" in err and "Traceback" not in err, err[-2000:]
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
