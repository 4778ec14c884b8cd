"""Local service processes: start, wait until ready, stop (used by ``reflectvlm eval``
when no service URL is given, and by ``reflectvlm up``, see :mod:`orchestrator.up`)."""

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

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    def stop(self, timeout: float = 10.0) -> None:
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGTERM)
            try:
                self.process.wait(timeout)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()


def _pdeathsig_hook():
    """A ``preexec_fn`` (Linux) that has the child sent SIGTERM when the thread that
    started it dies, even by SIGKILL; ``None`` where that is not available. libc is
    loaded here, in the parent: the forked child only makes the one C call."""
    if sys.platform != "linux":
        return None
    try:
        import ctypes

        prctl = ctypes.CDLL(None, use_errno=True).prctl
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig, sigterm = 1, int(signal.SIGTERM)
    return lambda: prctl(pr_set_pdeathsig, sigterm)


def spawn_process(name: str, cmd: list[str], url: str, log_path: Path | None = None,
                  env: dict[str, str] | None = None, new_session: bool = False,
                  die_with_parent: bool = False) -> ServiceProcess:
    """Start ``cmd`` as a child (output appended to ``log_path``, else discarded); no waiting.

    ``new_session``: the child does not get the terminal's Ctrl-C (the parent stops it).
    ``die_with_parent`` (Linux): the child is sent SIGTERM if the starting thread dies.
    """
    if log_path is not None:
        log_path.parent.mkdir(parents=True, exist_ok=True)
        out = open(log_path, "ab")
    else:
        out = subprocess.DEVNULL
    try:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=new_session,
                                preexec_fn=_pdeathsig_hook() if die_with_parent else None)
    finally:
        if log_path is not None:
            out.close()  # the child holds its own descriptor
    return ServiceProcess(name, url, proc, log_path)


def spawn_service(service: str, port: int | None = None, host: str = "127.0.0.1", log_dir: Path | None = None,
                  extra_env: dict[str, str] | None = None, args: list[str] | None = None,
                  new_session: bool = False, die_with_parent: bool = False) -> ServiceProcess:
    """Start ``reflectvlm serve <service>`` as a child process, without waiting for it."""
    port = port or free_port(host)
    cmd = [sys.executable, "-m", "orchestrator.cli", "serve", service, "--host", host, "--port", str(port),
           *(args or [])]
    env = dict(os.environ, **(extra_env or {}))
    log_path = log_dir / f"{service}-{port}.log" if log_dir is not None else None
    return spawn_process(service, cmd, f"http://{host}:{port}", log_path, env, new_session, die_with_parent)


def log_tail(path: Path | None, lines: int = 15) -> str:
    """The last ``lines`` lines of a log file ('' when there is none)."""
    if path is None or not path.exists():
        return ""
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - 16384))
        text = f.read().decode("utf-8", "replace")
    return "\n".join(text.splitlines()[-lines:])


class ServiceStartError(RuntimeError):
    """A started service exited, or says on /readyz that it will never be ready (its reason)."""


def is_ready(proc: ServiceProcess) -> bool:
    """``True`` when the service answers /readyz with 200; raises :class:`ServiceStartError`
    if it exited, or if its /readyz says it will never be ready (``"final": true``)."""
    if proc.process.poll() is not None:
        tail = log_tail(proc.log_path)
        last = tail.strip().splitlines()[-1] if tail.strip() else ""
        raise ServiceStartError(f"{proc.name} exited with code {proc.process.returncode} before it was ready"
                                + (f": {last}" if last else "")
                                + (f" (its log: {proc.log_path})" if proc.log_path else ""))
    try:
        resp = httpx.get(f"{proc.url}/readyz", timeout=1.0)
    except httpx.HTTPError:
        return False
    if resp.status_code == 200:
        return True
    try:
        body = resp.json()
    except ValueError:
        return False
    if isinstance(body, dict) and body.get("final"):
        raise ServiceStartError(f"{proc.name} on {proc.url} will not become ready: {body.get('reason')}")
    return False


def wait_ready(procs: list[ServiceProcess], timeout: float = 60.0) -> None:
    """Wait until every service answers /readyz; raises when one exits, says it never
    will be ready, or the time is up."""
    deadline = time.monotonic() + timeout
    waiting = list(procs)
    while waiting:
        waiting = [p for p in waiting if not is_ready(p)]
        if not waiting:
            return
        if time.monotonic() > deadline:
            names = ", ".join(f"{p.name} on {p.url}" for p in waiting)
            raise TimeoutError(f"not ready within {timeout:.0f}s: {names}")
        time.sleep(0.1)


def start_service(service: str, port: int | None = None, host: str = "127.0.0.1", log_dir: Path | None = None,
                  extra_env: dict[str, str] | None = None, timeout: float = 60.0,
                  own_session: bool = False) -> ServiceProcess:
    """Start ``reflectvlm serve <service>`` as a child process and wait for /readyz.
    ``own_session``: the terminal's Ctrl-C does not reach it (the caller stops it, after
    its own clean stop), and it is sent SIGTERM if the starting thread dies."""
    proc = spawn_service(service, port, host, log_dir, extra_env, new_session=own_session,
                         die_with_parent=own_session)
    try:
        wait_ready([proc], timeout)
    except (TimeoutError, ServiceStartError) as exc:
        proc.process.kill()
        proc.process.wait()
        if isinstance(exc, ServiceStartError):
            raise
        raise TimeoutError(f"{service} on {proc.url} was not ready within {timeout:.0f}s") from None
    return proc
