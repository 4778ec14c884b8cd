"""What the model-server benchmarks share: latency statistics, a synthetic frame,
and a server app run under uvicorn on a loopback port (not a benchmark itself:
scripts/run_bench.sh skips names starting with ``_``)."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import numpy as np


def stats_ms(values: list[float]) -> dict:
    ms = np.array(values) * 1000
    return {"n": len(values), "median_ms": round(float(np.median(ms)), 2),
            "p95_ms": round(float(np.percentile(ms, 95)), 2), "mean_ms": round(float(ms.mean()), 2)}


def scene(rng: np.random.Generator, side: int) -> np.ndarray:
    """A frame like the simulator's: a shaded table and a few coloured blocks."""
    shade = np.linspace(150, 200, side, dtype=np.float32)[:, None, None]
    img = np.broadcast_to(shade * np.array([1.0, 0.95, 0.85], dtype=np.float32), (side, side, 3)).copy()
    for _ in range(5):
        x, y = rng.integers(0, side - side // 6, 2)
        w, h = rng.integers(side // 12, side // 5, 2)
        img[y: y + h, x: x + w] = rng.integers(0, 256, 3)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)  # a little sensor-like noise


@contextmanager
def serve_locally(app, checkpoint: Path, ready_timeout: float = 300.0) -> Iterator[str]:
    """``app`` under uvicorn in a thread on a free loopback port, once ``/readyz``
    answers 200; yields the base URL. A checkpoint that cannot load ends the run."""
    import uvicorn

    # proto=IPPROTO_TCP matters: asyncio sets TCP_NODELAY only on sockets whose proto
    # says TCP, and without it every response waits ~40 ms for a delayed ACK.
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", access_log=False))
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + ready_timeout
        while True:
            try:
                resp = httpx.get(f"{url}/readyz", timeout=5)
                if resp.status_code == 200:
                    break
                reason = resp.json().get("reason", "")
                if "does not exist" in reason or "cannot load" in reason or "failed" in reason:
                    raise SystemExit(f"the server cannot serve {checkpoint}: {reason}")
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise SystemExit(f"the server did not become ready within {ready_timeout:.0f} s")
            time.sleep(0.1)
        yield url
    finally:
        server.should_exit = True
        thread.join(30)
        sock.close()
