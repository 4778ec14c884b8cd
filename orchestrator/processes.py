"""Local service processes: start, wait until ready, stop (used by ``reflectvlm eval``
when no service URL is given, and by ``reflectvlm up``)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import httpx


def free_port(host: str = "127.0.0.1") -> int:
    with socket.socket() as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@dataclass
class ServiceProcess:
    name: str
    url: str
    process: subprocess.Popen
    log_path: Path | None

    def stop(self, timeout: float = 10.0) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def start_service(service: str, port: int | None = None, host: str = "127.0.0.1", log_dir: Path | None = None,
                  extra_env: dict[str, str] | None = None, timeout: float = 60.0) -> ServiceProcess:
    """Start ``reflectvlm serve <service>`` as a child process and wait for /readyz."""
    port = port or free_port(host)
    cmd = [sys.executable, "-m", "orchestrator.cli", "serve", service, "--host", host, "--port", str(port)]
    env = dict(os.environ, **(extra_env or {}))
    log_path = None
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        log_path = log_dir / f"{service}-{port}.log"
        out = open(log_path, "ab")
    else:
        out = subprocess.DEVNULL
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env)
    url = f"http://{host}:{port}"
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{service} exited with code {proc.returncode} before it was ready"
                               + (f"; see {log_path}" if log_path else ""))
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return ServiceProcess(service, url, proc, log_path)
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise TimeoutError(f"{service} on {url} was not ready within {timeout:.0f}s")
