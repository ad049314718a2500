"""A small synchronous client for `limode serve` (and any server that speaks openpi's convention)."""
from __future__ import annotations

import contextlib

import numpy as np

from limode.serve.wire import packb, unpackb


class ServerError(RuntimeError):
    """The server answered with an error map: `code`, `message` and any detail it gave."""

    def __init__(self, payload: dict):
        super().__init__(f"{payload.get('code', 'error')}: {payload.get('message', '')}")
        self.payload = payload
        self.code = payload.get("code")


class Client:
    """with Client("ws://127.0.0.1:8000") as c:
           c.reset(task="hammer-v3")
           action = c.act({"proprio": p, "object": o})"""

    def __init__(self, url: str, api_key: str | None = None, open_timeout: float = 30.0,
                 max_size: int | None = 16 << 20):
        from websockets.exceptions import InvalidStatus
        from websockets.sync.client import connect

        headers = {"Authorization": f"Api-Key {api_key}"} if api_key else None
        self._stack = contextlib.ExitStack()
        try:
            self._ws = self._stack.enter_context(connect(url, additional_headers=headers, open_timeout=open_timeout,
                                                         max_size=max_size, compression=None))
        except InvalidStatus as e:  # the server refused the handshake (a wrong API key: 401)
            body = e.response.body.decode(errors="replace").strip() if e.response.body else ""
            raise ServerError({"code": "refused", "message": f"{url}: HTTP {e.response.status_code} {body}".strip(),
                               "status": e.response.status_code}) from None
        try:
            self.metadata: dict = unpackb(self._ws.recv(timeout=open_timeout))
        except BaseException:
            self._stack.close()
            raise

    def request(self, msg: dict) -> dict:
        """Send one message, return the reply map (raises ServerError on an error reply)."""
        self._ws.send(packb(msg))
        reply = unpackb(self._ws.recv())
        if isinstance(reply, dict) and "error" in reply:
            raise ServerError(reply["error"])
        return reply

    def infer(self, obs: dict, task: str | None = None, prompt: str | None = None) -> dict:
        """The full reply to one observation: {"actions", "server_timing", "step"}."""
        return self.request(_with_task({"obs": obs}, task, prompt))

    def act(self, obs: dict, task: str | None = None, prompt: str | None = None) -> np.ndarray:
        return self.infer(obs, task, prompt)["actions"]

    def reset(self, task: str | None = None, prompt: str | None = None) -> dict:
        """Start a new episode (empty history window), optionally on another task."""
        return self.request(_with_task({"reset": True}, task, prompt))

    def close(self) -> None:
        self._stack.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _with_task(msg: dict, task: str | None, prompt: str | None) -> dict:
    """`msg` with the task name and / or instruction that were given."""
    return {**msg, **({"task": task} if task is not None else {}), **({"prompt": prompt} if prompt is not None else {})}
