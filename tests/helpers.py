"""Test helpers shared across the test tree (import as ``tests.helpers``)."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import uvicorn

LOOPBACK = "127.0.0.1"


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port free on ``host`` right now (for servers that must be given a port)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


def wait_for_http(url: str, timeout: float = 30.0, expect_status: int | None = 200) -> httpx.Response:
    """Poll ``url`` until it answers (with ``expect_status`` unless ``None``)."""
    deadline = time.monotonic() + timeout
    last: Exception | str = "no answer"
    while time.monotonic() < deadline:
        try:
            resp = httpx.get(url, timeout=2.0)
            if expect_status is None or resp.status_code == expect_status:
                return resp
            last = f"status {resp.status_code}: {resp.text[:200]}"
        except httpx.HTTPError as exc:
            last = exc
        time.sleep(0.05)
    raise TimeoutError(f"{url} did not answer within {timeout}s (last: {last})")


def wait_not_ready(base_url: str, reason: str, timeout: float = 30.0) -> httpx.Response:
    """Poll ``/readyz`` until its 503 gives a reason containing ``reason`` (a model that
    failed to load); returns that answer, or the last one when the time ran out."""
    resp = wait_for_http(f"{base_url}/readyz", expect_status=None)
    deadline = time.monotonic() + timeout
    while reason not in resp.text and time.monotonic() < deadline:
        time.sleep(0.05)
        resp = httpx.get(f"{base_url}/readyz")
    return resp


@contextlib.contextmanager
def serve_app(app: Any, *, host: str = LOOPBACK, timeout: float = 30.0, **config: Any) -> Iterator[str]:
    """Run an ASGI app under real uvicorn on a free loopback port, in a thread.

    Yields the base URL (``http://127.0.0.1:PORT``). The app's lifespan (startup and
    shutdown) runs; the server stops when the block ends.

        with serve_app(create_app(...)) as base_url:
            httpx.get(f"{base_url}/healthz")
    """
    # IPPROTO_TCP so asyncio sets TCP_NODELAY (else every response waits ~40 ms for a delayed ACK)
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, 0))
    port = sock.getsockname()[1]
    options: dict[str, Any] = {"log_level": "warning", "lifespan": "on", "access_log": False}
    options.update(config)
    server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, **options))
    errors: list[BaseException] = []

    def run() -> None:
        try:
            server.run(sockets=[sock])
        except BaseException as exc:  # surfaced in the main thread below
            errors.append(exc)

    thread = threading.Thread(target=run, name=f"uvicorn-{port}", daemon=True)
    thread.start()
    deadline = time.monotonic() + timeout
    while not server.started:
        if errors or not thread.is_alive():
            sock.close()
            raise RuntimeError(f"uvicorn failed to start on {host}:{port}: {errors[0] if errors else 'thread exited'}")
        if time.monotonic() > deadline:
            server.should_exit = True
            thread.join(5)
            sock.close()
            raise TimeoutError(f"uvicorn did not start on {host}:{port} within {timeout}s")
        time.sleep(0.01)
    try:
        yield f"http://{host}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout)
        sock.close()
        if thread.is_alive():
            raise RuntimeError(f"uvicorn on {host}:{port} did not stop within {timeout}s")


class StopAfter(threading.Event):
    """A stop event that sets itself at its ``looks``-th ``is_set()``: a Ctrl-C that
    lands at a chosen step of a loop that looks once per step."""

    def __init__(self, looks: int) -> None:
        super().__init__()
        self.looks = looks

    def is_set(self) -> bool:
        self.looks -= 1
        if self.looks <= 0:
            self.set()
        return super().is_set()
