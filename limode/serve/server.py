"""`limode serve`: a policy checkpoint behind a WebSocket, one model for every client.

Protocol (openpi's convention, so its clients connect unchanged; arrays as in `limode.serve.wire`):
    connect (optional header `Authorization: Api-Key KEY`)  ->  server sends a metadata map
    {"obs": {key: array}, "task": name | "prompt": text}     ->  {"actions": (A,) float32,
                                                                 "server_timing": {...}, "step": n}
    {"reset": true[, "task" | "prompt"]}                      ->  {"reset": true, "task": name}
    anything malformed                                        ->  {"error": {"code", "message", ...}}
Observation keys may also sit at the top level of the map (openpi's flat layout). The task is
sticky per connection; the first observation of an episode needs one unless the server was
started with --task. `GET /healthz` answers 200.

Each connection has its own history window of cached frame tokens (the policy's T frames; the
episode start repeats the first frame, as in training and in `limode eval`). Observations that
arrive within `batch_window_ms` of each other (up to `max_batch`) run as one batched forward on a
single inference thread; the request queue is bounded (`max_queue`), so a flood of clients waits
for room instead of growing memory, each connection buffers at most 4 unread frames, and
connections beyond `max_connections` are refused (503). A bad message gets a structured error on its connection,
which stays open; an oversized frame (> `max_message_bytes`) closes that connection (code 1009).
Tracebacks go to the server's log, never to a client.
"""
from __future__ import annotations

import asyncio
import hmac
import logging
import signal
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from collections import OrderedDict
from dataclasses import dataclass, field
from http import HTTPStatus
from pathlib import Path

import numpy as np
import torch

from websockets.exceptions import ConnectionClosed

from limode.serve.wire import WireError, packb, unpackb
from limode.sections import ServeConfig

log = logging.getLogger("limode.serve")
def _clip(text: str, n: int = 120) -> str:
    """A client's text as an error quotes it: at most n characters (a 100 KB prompt is not echoed back)."""
    return repr(text) if len(text) <= n else f"{text[:n]!r}... ({len(text)} characters)"


LANG_CACHE = 1024  # instruction embeddings kept (task names and free-text prompts)


class RequestError(ValueError):
    """A request the server refuses, with what the client should be told."""

    def __init__(self, code: str, message: str, **detail):
        super().__init__(message)
        self.payload = {"code": code, "message": message, **detail}


@dataclass
class _Conn:
    window: torch.Tensor | None = None  # (T, n_tok, C) cached frame tokens of this episode
    task: str | None = None
    prompt: str | None = None
    lang: torch.Tensor | None = None  # (D,)
    task_id: int | None = None
    step: int = 0
    last_total_ms: float | None = None


@dataclass
class _Request:
    conn: _Conn
    obs: dict  # key -> tensor (*shape)
    future: asyncio.Future
    t_in: float = field(default_factory=time.perf_counter)


class PolicyServer:
    """Serve one checkpoint. `await server.serve()` runs until cancelled; `start()` / `stop()` run
    it on a background thread (tests, `limode bench --serve`, `limode eval --server`'s checks)."""

    def __init__(self, checkpoint: Path | str, config: ServeConfig | None = None):
        from limode.benchmarks import get_benchmark
        from limode.checkpoint import checkpoint_learner, load_checkpoint

        self.cfg = config or ServeConfig()
        self.checkpoint = Path(checkpoint)
        self.policy, self.spec = load_checkpoint(self.checkpoint)
        self.policy.eval()
        self.bench = get_benchmark(self.spec.get("benchmark", "metaworld"))
        self.tasks = list(self.spec.get("tasks", ()))
        self.learner = checkpoint_learner(self.spec)  # how this checkpoint picks a task's network
        self.by_id = self.learner.needs_task_id()
        # a policy that selects by the batch's instruction (L2M's keys) runs one instruction per batch
        self.per_instruction = self.learner.per_instruction
        self.T = self.policy.cfg.history
        self._lang_cache: OrderedDict[str, torch.Tensor] = OrderedDict()  # bounded: clients choose prompts
        if self.cfg.task is not None:
            self._resolve_task(self.cfg.task, None)  # a bad --task fails at start, not per client
        self.stats = {"batches": 0, "requests": 0, "max_batch_seen": 0}
        self._loop: asyncio.AbstractEventLoop | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._stop: asyncio.Event | None = None
        self.port: int | None = None
        self._connections = 0

    # ------------------------------------------------------------------ tasks and language
    def metadata(self) -> dict:
        from limode import __version__

        return {"server": "limode", "version": __version__, "checkpoint": self.checkpoint.name,
                "method": self.spec.get("method", self.spec.get("backbone")), "benchmark": self.bench.name,
                "tasks": self.tasks, "needs_task_id": self.by_id, "default_task": self.cfg.task,
                "history": self.T, "action_dim": self.policy.action_dim,
                "obs": {k: {"shape": list(v), "dtype": "uint8" if len(v) == 3 else "float32"}
                        for k, v in self.policy.obs_shapes.items()},
                "max_batch": self.cfg.max_batch}

    def _resolve_task(self, task: str | None, prompt: str | None) -> tuple[str, torch.Tensor, int | None]:
        """(task name or prompt, instruction embedding (D,), task id or None) for a request."""
        from limode.policy.language import embed_minilm, task_embeddings

        if task is None and prompt is not None:  # an instruction: the benchmark task it names, if any
            named = [t for t in self.bench.tasks if self.bench.instruction(t) == prompt]
            task = named[0] if named else None
            if task is None:
                if self.by_id:
                    raise RequestError("unknown_task", f"this policy picks its adapters by task id; {_clip(prompt)} is "
                                       f"not the instruction of a task it learned ({self.tasks})")
                if self.policy.cfg.language != "minilm":
                    raise RequestError("unknown_task", f"a {self.policy.cfg.language} language policy knows only "
                                       f"its benchmark's instructions; {_clip(prompt)} is none of them")
                return prompt, self._embedding(prompt, lambda: embed_minilm([prompt])[0]), None
        if task is None:
            raise RequestError("missing_task", "no task: send \"task\" (a task name) or \"prompt\" (its instruction) "
                               "with the first observation, or start the server with --task")
        if not isinstance(task, str):
            raise RequestError("bad_task", f"\"task\" must be a string, got {type(task).__name__}")
        if len(task) > 200:  # no task has such a name: not looked up, and not echoed back whole
            raise RequestError("unknown_task", f"unknown task {_clip(task)}")
        try:
            self.bench.check_task(task)
        except ValueError as e:
            raise RequestError("unknown_task", str(e)) from None
        task_id = None
        if self.by_id:
            if task not in self.tasks:
                raise RequestError("unknown_task", f"this policy picks its adapters by task id (TAIL-style) and has "
                                   f"none for {_clip(task)}; it learned {self.tasks}")
            task_id = self.tasks.index(task)
        return task, self._embedding(task, lambda: task_embeddings(self.bench, [task], self.policy.cfg.language)[0]), \
            task_id

    def _embedding(self, key: str, make) -> torch.Tensor:
        if key in self._lang_cache:
            self._lang_cache.move_to_end(key)
            return self._lang_cache[key]
        emb = self._lang_cache[key] = torch.from_numpy(np.asarray(make(), dtype=np.float32))
        while len(self._lang_cache) > LANG_CACHE:
            self._lang_cache.popitem(last=False)
        return emb

    # ------------------------------------------------------------------ request checks
    def _parse_obs(self, msg: dict) -> dict:
        raw = msg.get("obs", None)
        if raw is None:  # openpi's flat layout: observation keys at the top level
            raw = {k: v for k, v in msg.items() if k in self.policy.obs_shapes}
        if not isinstance(raw, dict):
            raise RequestError("bad_observation", f"\"obs\" must be a map of arrays, got {type(raw).__name__}")
        out = {}
        for key, shape in self.policy.obs_shapes.items():
            if key not in raw:
                raise RequestError("missing_key", f"observation key {key!r} missing", key=key,
                                   expected=sorted(self.policy.obs_shapes), got=sorted(map(str, raw)))
            v = raw[key]
            image = len(shape) == 3
            want = {"shape": list(shape), "dtype": "uint8" if image else "float32"}
            if isinstance(v, list):  # plain lists (clients without numpy): the same checks as arrays
                try:
                    v = np.asarray(v)
                except (TypeError, ValueError, OverflowError):
                    raise RequestError("bad_observation", f"{key!r}: not a numeric array", key=key, expected=want) from None
                if image and v.dtype.kind in "iu" and v.size and (v.min() < 0 or v.max() > 255):
                    raise RequestError("bad_dtype", f"{key!r}: image values outside 0-255", key=key, expected=want)
                if image and v.dtype.kind in "iu":
                    v = v.astype(np.uint8)
            if not isinstance(v, np.ndarray):
                raise RequestError("bad_observation", f"{key!r}: expected an array, got {type(v).__name__}", key=key,
                                   expected=want)
            got = {"shape": list(v.shape), "dtype": str(v.dtype)}
            if tuple(v.shape) != tuple(shape):
                raise RequestError("bad_shape", f"{key!r} has shape {list(v.shape)}, expected {list(shape)}", key=key,
                                   expected=want, got=got)
            if image and v.dtype != np.uint8:
                raise RequestError("bad_dtype", f"{key!r} is {v.dtype}, expected uint8 (H, W, 3)", key=key,
                                   expected=want, got=got)
            if not image:
                if v.dtype.kind != "f":
                    raise RequestError("bad_dtype", f"{key!r} is {v.dtype}, expected a float array", key=key,
                                       expected=want, got=got)
                v = v.astype(np.float32)  # checked after the cast: 1e300 (float64) is inf in float32
                if not np.isfinite(v).all():
                    raise RequestError("non_finite", f"{key!r} holds NaN or inf (or a value beyond float32's range)",
                                       key=key, expected=want, got=got)
            out[key] = torch.from_numpy(np.array(v))  # a copy: frombuffer arrays are read-only
        return out

    # ------------------------------------------------------------------ inference
    @torch.no_grad()
    def _infer(self, batch: list[_Request]) -> list[np.ndarray | RequestError]:
        """One batched forward per task id group (one group unless the policy needs task ids). A
        request whose action is not finite gets an error, and its history does not advance."""
        from limode.policy.rollout import RolloutPolicy

        results: list[np.ndarray | None] = [None] * len(batch)
        groups: dict = {}
        for i, r in enumerate(batch):
            groups.setdefault((r.conn.task_id, r.conn.task if self.per_instruction else None), []).append(i)
        for (task_id, _), idx in groups.items():
            policy = self.learner.select_task(self.policy, task_id) if task_id is not None else self.policy
            obs = {k: torch.stack([batch[i].obs[k] for i in idx]) for k in self.policy.obs_shapes}
            lang = torch.stack([batch[i].conn.lang for i in idx])  # (n, D)
            kept = [batch[i].conn.window for i in idx]  # (T, n_tok, C) each, None at an episode's start
            fresh = torch.tensor([w is None for w in kept])
            if all(w is None for w in kept):
                rp = RolloutPolicy(policy, lang)
                rp.observe(obs)
            else:
                blank = next(w for w in kept if w is not None)
                rp = RolloutPolicy(policy, lang, torch.stack([blank if w is None else w for w in kept]))
                rp.observe(obs, fresh=fresh)  # fresh rows start a window, the others slide by one frame
            windows = rp.window  # (n, T, n_tok, C)
            actions = rp.act().numpy()  # (n, A)
            finite = np.isfinite(actions).all(-1)  # (n,)
            for j, i in enumerate(idx):  # histories advance only once their (finite) actions exist
                if not finite[j]:
                    results[i] = RequestError("non_finite_action", "the policy's action is NaN or inf for this "
                                              "observation; the history was not advanced")
                    continue
                batch[i].conn.window = windows[j].clone()  # its own tensor: no view pins the batch's
                results[i] = actions[j].astype(np.float32)
        return results

    async def _batcher(self, queue: asyncio.Queue, executor) -> None:
        loop = asyncio.get_running_loop()
        while True:
            batch = [await queue.get()]
            deadline = loop.time() + self.cfg.batch_window_ms / 1000
            # wait for more only while other connections could still send (a lone client never waits)
            while len(batch) < min(self.cfg.max_batch, self._connections):
                timeout = deadline - loop.time()
                if timeout <= 0:
                    break
                try:
                    batch.append(await asyncio.wait_for(queue.get(), timeout))
                except asyncio.TimeoutError:
                    break
            t0 = time.perf_counter()
            try:
                actions = await loop.run_in_executor(executor, self._infer, batch)
            except Exception:
                log.exception("inference failed on a batch of %d", len(batch))
                for r in batch:
                    if not r.future.done():
                        r.future.set_exception(RequestError("internal", "inference failed; see the server log"))
                continue
            infer_ms = (time.perf_counter() - t0) * 1000
            self.stats["batches"] += 1
            self.stats["requests"] += len(batch)
            self.stats["max_batch_seen"] = max(self.stats["max_batch_seen"], len(batch))
            for r, a in zip(batch, actions):
                if r.future.done():
                    continue
                if isinstance(a, RequestError):
                    r.future.set_exception(a)
                else:
                    r.future.set_result((a, infer_ms, len(batch), (t0 - r.t_in) * 1000))

    # ------------------------------------------------------------------ connections
    async def _handle(self, ws, queue: asyncio.Queue) -> None:
        self._connections += 1
        try:
            await self._session(ws, queue)
        finally:
            self._connections -= 1

    async def _session(self, ws, queue: asyncio.Queue) -> None:
        try:
            await self._frames(ws, queue)
        except ConnectionClosed as e:  # a client that leaves without a close frame: one line, no traceback
            log.info("client %s disconnected (%s)", _peer(ws), e)

    async def _frames(self, ws, queue: asyncio.Queue) -> None:
        conn = _Conn()
        await ws.send(packb(self.metadata()))
        async for frame in ws:
            t_in = time.perf_counter()
            try:
                if isinstance(frame, str):
                    raise RequestError("bad_message", "text frame: send msgpack in binary frames")
                try:
                    msg = unpackb(frame)
                except WireError as e:
                    raise RequestError("bad_message", str(e)) from None
                if not isinstance(msg, dict):
                    raise RequestError("bad_message", f"a message is a msgpack map, got {type(msg).__name__}")
                reply = await self._answer(conn, msg, queue)
                if "actions" in reply:
                    reply["server_timing"]["prev_total_ms"] = conn.last_total_ms
                    conn.last_total_ms = (time.perf_counter() - t_in) * 1000
            except RequestError as e:
                reply = {"error": e.payload}
            except Exception:
                log.exception("request failed")
                reply = {"error": {"code": "internal", "message": "internal error; see the server log"}}
            try:
                await ws.send(packb(reply))
            except ConnectionClosed:  # the client left while its request ran
                return

    async def _answer(self, conn: _Conn, msg: dict, queue: asyncio.Queue) -> dict:
        task, prompt = msg.get("task"), msg.get("prompt", msg.get("instruction"))
        if prompt is not None and not isinstance(prompt, str):
            raise RequestError("bad_task", f"\"prompt\" must be a string, got {type(prompt).__name__}")
        reset = msg.get("reset", False)
        if not isinstance(reset, bool):
            raise RequestError("bad_message", f"\"reset\" must be true or false, got {type(reset).__name__}")
        loop = asyncio.get_running_loop()
        if reset:
            conn.window, conn.step = None, 0
            if task is not None or prompt is not None:
                conn.task, conn.lang, conn.task_id = await loop.run_in_executor(None, self._resolve_task, task, prompt)
            return {"reset": True, "task": conn.task}
        obs = self._parse_obs(msg)
        if (task is not None and task != conn.task) or (prompt is not None and prompt != conn.prompt):
            # off the event loop: a first prompt computes its embedding (and may load the encoder)
            name, lang, task_id = await loop.run_in_executor(None, self._resolve_task, task, prompt)
            conn.prompt = prompt
            if conn.task is not None and name != conn.task and conn.window is not None:
                conn.window, conn.step = None, 0  # a new task starts a new episode
            conn.task, conn.lang, conn.task_id = name, lang, task_id
        elif conn.task is None:
            conn.task, conn.lang, conn.task_id = self._resolve_task(self.cfg.task, None)
        future = loop.create_future()
        await queue.put(_Request(conn, obs, future))  # waits while the queue is full: backpressure
        action, infer_ms, batch, queue_ms = await future
        conn.step += 1
        return {"actions": action, "step": conn.step,
                "server_timing": {"infer_ms": infer_ms, "queue_ms": queue_ms, "batch_size": batch}}

    def _process_request(self, connection, request):
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, "OK\n")
        if self._connections >= self.cfg.max_connections:
            return connection.respond(HTTPStatus.SERVICE_UNAVAILABLE,
                                      f"server full ({self.cfg.max_connections} connections); retry later\n")
        key = self.cfg.api_key
        if key:
            header = request.headers.get("Authorization", "")
            given = header[len("Api-Key "):] if header.startswith("Api-Key ") else ""
            if not hmac.compare_digest(given.encode(), key.encode()):
                return connection.respond(HTTPStatus.UNAUTHORIZED, "missing or wrong API key "
                                          "(header 'Authorization: Api-Key KEY')\n")
        return None

    async def serve(self, on_ready=None) -> None:
        from websockets.asyncio.server import serve

        torch.set_num_threads(self.cfg.threads)
        queue: asyncio.Queue = asyncio.Queue(maxsize=self.cfg.max_queue)
        self._stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        on_main = threading.current_thread() is threading.main_thread()
        if on_main:  # SIGTERM (docker stop, systemd) stops like Ctrl-C: close frames sent, exit 0

            def on_term():
                log.info("SIGTERM: closing connections and stopping")
                self._stop.set()

            previous = signal.getsignal(signal.SIGTERM)
            loop.add_signal_handler(signal.SIGTERM, on_term)
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="limode-infer") as executor:
            batcher = asyncio.create_task(self._batcher(queue, executor))
            try:
                async with serve(lambda ws: self._handle(ws, queue), self.cfg.host, self.cfg.port,
                                 process_request=self._process_request, max_size=self.cfg.max_message_bytes,
                                 max_queue=4, compression=None) as server:  # at most 4 unread frames each
                    self.port = server.sockets[0].getsockname()[1]
                    if on_ready:
                        on_ready(self)
                    await self._stop.wait()
            finally:
                batcher.cancel()
                if on_main:
                    loop.remove_signal_handler(signal.SIGTERM)
                    signal.signal(signal.SIGTERM, previous)  # the caller's handler back

    # ------------------------------------------------------------------ background thread
    def start(self) -> "PolicyServer":
        """Serve on a background thread; returns once the socket listens (`self.port`)."""
        def run():
            self._loop = asyncio.new_event_loop()
            try:
                self._loop.run_until_complete(self.serve(lambda _: self._ready.set()))
            except Exception:
                log.exception("server stopped")
                self._ready.set()
            finally:
                self._loop.close()

        self._thread = threading.Thread(target=run, name="limode-serve", daemon=True)
        self._thread.start()
        self._ready.wait(60)
        if self.port is None:
            raise RuntimeError(f"limode serve: could not listen on {self.cfg.host}:{self.cfg.port}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and not self._loop.is_closed():
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(30)

    @property
    def url(self) -> str:
        return f"ws://{self.cfg.host}:{self.port}"


def _peer(ws) -> str:
    try:
        host, port = ws.remote_address[:2]
        return f"{host}:{port}"
    except (TypeError, ValueError, AttributeError):
        return "?"


def serve_forever(checkpoint: Path | str, cfg: ServeConfig, on_ready=None) -> None:
    """`limode serve`: serve `checkpoint` until Ctrl-C or SIGTERM (both stop it cleanly)."""
    server = PolicyServer(checkpoint, cfg)
    try:
        asyncio.run(server.serve(on_ready))
    except OSError as e:
        raise ValueError(f"cannot listen on {cfg.host}:{cfg.port} ({e})") from None
    except KeyboardInterrupt:
        pass


