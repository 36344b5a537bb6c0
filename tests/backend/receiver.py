"""A real webhook receiver on 127.0.0.1 (never any other address) for the outbox tests.

Each path has a behaviour given as a list of answers consumed one per request (the last one
repeats): an int status, ("retry-after", status, seconds), ("sleep", seconds, status) or
("hang", status) -- hang holds the request until the receiver closes, as a receiver that
never answers would.
"""

from __future__ import annotations

import http.server
import threading
import time
from dataclasses import dataclass
from typing import Any

from tests.backend.stack import Stack


@dataclass(frozen=True)
class Hit:
    path: str
    headers: dict[str, str]
    body: bytes
    at: float
    """time.time() when the request was read."""


class _Handler(http.server.BaseHTTPRequestHandler):
    server: Receiver

    def log_message(self, format: str, *args: object) -> None:  # noqa: A002
        pass

    def do_POST(self) -> None:
        body = self.rfile.read(int(self.headers.get("content-length", "0")))
        path = self.path.split("?")[0]
        hit = Hit(path, {k.lower(): v for k, v in self.headers.items()}, body, time.time())
        with self.server.lock:
            self.server.hits.append(hit)
            plan = self.server.plans.get(path, [200])
            answer = plan.pop(0) if len(plan) > 1 else plan[0]
        headers: dict[str, str] = {}
        if isinstance(answer, tuple) and answer[0] == "sleep":
            self.server.stopping.wait(answer[1])
            status = answer[2]
        elif isinstance(answer, tuple) and answer[0] == "hang":
            self.server.stopping.wait(120)
            status = answer[1]
        elif isinstance(answer, tuple) and answer[0] == "retry-after":
            status, headers = answer[1], {"retry-after": str(answer[2])}
        else:
            status = int(answer)
        try:
            self.send_response(status)
            for name, value in headers.items():
                self.send_header(name, value)
            self.send_header("content-length", "2")
            self.end_headers()
            self.wfile.write(b"ok")
        except OSError:  # the sender gave up (timeout, killed worker)
            pass


class Receiver(http.server.ThreadingHTTPServer):
    daemon_threads = True

    def __init__(self) -> None:
        super().__init__(("127.0.0.1", 0), _Handler)
        self.hits: list[Hit] = []
        self.plans: dict[str, list[Any]] = {}
        self.lock = threading.Lock()
        self.stopping = threading.Event()
        self._thread = threading.Thread(target=self.serve_forever, daemon=True)

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.server_address[1]}"

    def plan(self, path: str, *answers: Any) -> str:
        """Set a path's answers; returns its URL."""
        with self.lock:
            self.plans[path] = list(answers)
        return self.base_url + path

    def hits_for(self, path: str) -> list[Hit]:
        with self.lock:
            return [h for h in self.hits if h.path == path]

    def wait_for(self, path: str, n: int, timeout_s: float, what: str = "") -> list[Hit]:
        deadline = time.monotonic() + timeout_s
        while len(hits := self.hits_for(path)) < n:
            if time.monotonic() > deadline:
                raise AssertionError(f"{path}: {len(hits)} of {n} requests {what}")
            time.sleep(0.05)
        return hits

    def __enter__(self) -> Receiver:
        self._thread.start()
        return self

    def __exit__(self, *_: object) -> None:
        self.stopping.set()
        self.shutdown()
        self.server_close()


def with_webhook_settings(stack: Stack, values: dict[str, Any]) -> Stack:
    """The stack with webhook settings for the API (settings) and worker processes (env)."""
    stack.settings = stack.settings.model_copy(update=values)
    for name, value in values.items():
        stack.env[f"TUBEWATCH_{name.upper()}"] = str(value)
    return stack
