"""``reflectvlm up``: the whole system as local processes (DESIGN.md 2, 9).

Redis (started as a child only when none answers at the configured URL), ``N`` sim
workers, the VLM server, the dynamics server when asked for, and the orchestrator
API, each as a ``reflectvlm serve ...`` child on its port, plus ``M`` DAgger
workers (``reflectvlm worker``, pulling rollout jobs from that Redis and stepping on
those sim workers). Every ``/readyz`` is waited for; on Ctrl-C or SIGTERM, or when a
child dies, everything stops, in reverse order.

    with Stack(sim_workers=2) as stack:
        httpx.post(f"{stack.urls['orchestrator']}/v1/episodes", json=...)

Ports: ``port_base`` B gives the orchestrator B, the first sim worker B+1, the VLM
server B+2, the dynamics server B+3 and further sim workers B+4, B+5 ...; without
it they come from the settings (``REFLECTVLM_ORCH_PORT``, ``_SIM_PORT``, ``_VLM_PORT``,
``_DYN_PORT``: 8000, 8001, 8002, 8003); ``port_base=0`` takes free ports (tests).
"""

from __future__ import annotations

import ipaddress
import os
import shutil
import signal
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any
from urllib.parse import urlsplit

import redis

from services.common.settings import (
    REPO_ROOT,
    DynamicsServerSettings,
    SimWorkerSettings,
    VLMServerSettings,
    env_var,
    load_settings,
)

from .processes import ServiceProcess, free_port, log_tail, spawn_process, spawn_service, wait_ready
from .settings import OrchestratorSettings, WorkerSettings

DYNAMICS_PORT_OFFSET = 3
DEFAULT_LOG_DIR = REPO_ROOT / "runs" / "up" / "logs"


class StackError(RuntimeError):
    """The stack could not start, or a child of it died."""


@dataclass
class StackEntry:
    """One row of the table: a service, where it answers, and who runs it."""

    name: str
    url: str | None
    process: ServiceProcess | None = None
    note: str = ""


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((host, port))
        except OSError:
            return False
    return True


def _is_local(host: str | None) -> bool:
    if host in (None, "", "localhost"):
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def redis_answers(url: str, timeout: float = 1.0) -> bool:
    client = redis.Redis.from_url(url, socket_timeout=timeout, socket_connect_timeout=timeout)
    try:
        return bool(client.ping())
    except redis.RedisError:
        return False
    finally:
        client.close()


@dataclass
class Stack:
    """Local processes of the whole system; a context manager (stops on exit).

    ``urls`` after start: ``orchestrator``, ``vlm_server``, ``dynamics_server``
    (``None`` unless running or configured), ``sim_workers`` (a list) and ``redis``.
    ``dagger_workers``: ``reflectvlm worker`` processes on that Redis and those sim
    workers (each job's checkpoint in process, unless ``REFLECTVLM_WORKER_VLM_URL``).
    """

    sim_workers: int = 1
    host: str = "127.0.0.1"
    port_base: int | None = None
    redis_url: str | None = None  # default: the orchestrator settings' (REFLECTVLM_ORCH_REDIS_URL)
    vlm: bool = True
    dynamics: bool = False
    orchestrator: bool = True
    orchestrator_workers: int = 1
    dagger_workers: int = 0
    vlm_checkpoint: str | None = None
    log_dir: Path | None = DEFAULT_LOG_DIR
    env: dict[str, str] = field(default_factory=dict)  # extra environment for every child
    ready_timeout: float = 180.0
    entries: list[StackEntry] = field(default_factory=list, init=False)
    urls: dict[str, Any] = field(default_factory=dict, init=False)
    redis_started: bool = field(default=False, init=False)

    def __post_init__(self) -> None:
        if self.sim_workers < 1:
            raise ValueError(f"sim_workers must be at least 1, got {self.sim_workers}")
        if self.dagger_workers < 0:
            raise ValueError(f"dagger_workers must be 0 or more, got {self.dagger_workers}")
        if self.port_base is not None and not 0 <= self.port_base <= 65535 - 4 - self.sim_workers:
            raise ValueError(f"port_base must be 0 (free ports) or leave room for the stack's ports, "
                             f"got {self.port_base}")
        self.log_dir = Path(self.log_dir) if self.log_dir is not None else None

    # --- context manager --------------------------------------------------------

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    # --- ports ------------------------------------------------------------------

    def _ports(self) -> dict[str, Any]:
        if self.port_base == 0:
            pick = lambda: free_port(self.host)  # noqa: E731
            return {"orchestrator": pick(), "sim_workers": [pick() for _ in range(self.sim_workers)],
                    "vlm_server": pick(), "dynamics_server": pick()}
        if self.port_base is not None:
            base = self.port_base
            orch, sim0, vlm, dyn = base, base + 1, base + 2, base + DYNAMICS_PORT_OFFSET
        else:
            orch = load_settings(OrchestratorSettings).port
            sim0 = load_settings(SimWorkerSettings).port
            vlm = load_settings(VLMServerSettings).port
            dyn = load_settings(DynamicsServerSettings).port
        taken = {orch, sim0, vlm, dyn}
        sims, nxt = [sim0], max(taken) + 1
        while len(sims) < self.sim_workers:
            if nxt not in taken:
                sims.append(nxt)
            nxt += 1
        return {"orchestrator": orch, "sim_workers": sims, "vlm_server": vlm, "dynamics_server": dyn}

    def _check_free(self, name: str, port: int) -> None:
        if not _port_free(self.host, port):
            raise StackError(f"port {port} on {self.host} (for {name}) is in use: is another stack running? "
                             "Stop it, or pick other ports with --port-base")

    # --- start / stop -----------------------------------------------------------

    def _spawn(self, service: str, port: int, extra_env: dict[str, str] | None = None,
               args: list[str] | None = None) -> ServiceProcess:
        proc = spawn_service(service, port, self.host, self.log_dir, {**self.env, **(extra_env or {})}, args,
                             new_session=True, die_with_parent=threading.current_thread() is threading.main_thread())
        self.entries.append(StackEntry(service, proc.url, proc))
        return proc

    def _start_redis(self, url: str) -> None:
        if redis_answers(url):
            self.entries.append(StackEntry("redis", url, None, "already running"))
            return
        parts = urlsplit(url)
        if parts.scheme != "redis" or not _is_local(parts.hostname):
            raise StackError(f"no Redis answers at {url}, and `reflectvlm up` starts Redis only on this machine "
                             "(redis://127.0.0.1:PORT); start it there, or point REFLECTVLM_ORCH_REDIS_URL "
                             "at one that runs")
        binary = shutil.which("redis-server")
        if binary is None:
            raise StackError(f"no Redis answers at {url} and redis-server is not installed: install it "
                             "(apt-get install redis-server, brew install redis) or point "
                             "REFLECTVLM_ORCH_REDIS_URL at a running Redis")
        port = parts.port or 6379
        host = parts.hostname if parts.hostname not in (None, "", "localhost") else "127.0.0.1"
        if not _port_free(host, port):
            raise StackError(f"port {port} is taken by something that is not an answering Redis ({url})")
        cmd = [binary, "--port", str(port), "--bind", host, "--save", "", "--appendonly", "no"]
        log = self.log_dir / f"redis-{port}.log" if self.log_dir is not None else None
        proc = spawn_process("redis", cmd, url, log, None, new_session=True,
                             die_with_parent=threading.current_thread() is threading.main_thread())
        self.entries.append(StackEntry("redis", url, proc, "started"))
        self.redis_started = True
        deadline = time.monotonic() + 15
        while not redis_answers(url, timeout=0.5):
            if not proc.alive:
                tail = log_tail(log)
                raise StackError(f"redis-server exited with code {proc.process.returncode}"
                                 + (f"; its log ends:\n{tail}" if tail else ""))
            if time.monotonic() > deadline:
                raise StackError(f"redis-server on port {port} did not answer within 15 s")
            time.sleep(0.05)

    def start(self) -> Stack:
        """Start everything and wait until ready; on any failure (or Ctrl-C) stop what started."""
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        orch_settings = load_settings(OrchestratorSettings)
        redis_url = self.redis_url or orch_settings.redis_url
        ports = self._ports()
        wanted = [("sim-worker", p) for p in ports["sim_workers"]]
        if self.vlm:
            wanted.append(("vlm-server", ports["vlm_server"]))
        if self.orchestrator:
            wanted.append(("orchestrator", ports["orchestrator"]))
        for name, port in wanted:
            self._check_free(name, port)

        self._start_redis(redis_url)
        sims = [self._spawn("sim-worker", port) for port in ports["sim_workers"]]
        vlm_url = orch_settings.vlm_url
        if self.vlm:
            env = {"REFLECTVLM_VLM_CHECKPOINT": self.vlm_checkpoint} if self.vlm_checkpoint else {}
            vlm_url = self._spawn("vlm-server", ports["vlm_server"], env).url
        dynamics_url = orch_settings.dynamics_url
        if self.dynamics:
            self._check_free("dynamics-server", ports["dynamics_server"])
            dynamics_url = self._spawn("dynamics-server", ports["dynamics_server"]).url
        elif dynamics_url:
            self.entries.append(StackEntry("dynamics-server", dynamics_url, None, "configured, not started here"))
        sim_urls = [p.url for p in sims]
        # the DAgger queue: where the API's runs enqueue and the workers pull (one Redis), and
        # the sim workers the rollouts step on
        queue_env = {env_var(WorkerSettings, "redis_url"): redis_url,
                     env_var(WorkerSettings, "sim_urls"): ",".join(sim_urls)}
        for k in range(self.dagger_workers):
            self._spawn_dagger_worker(k, queue_env)
        orch_url = None
        if self.orchestrator:
            env = {
                "REFLECTVLM_ORCH_REDIS_URL": redis_url,
                "REFLECTVLM_ORCH_SIM_URLS": ",".join(sim_urls),
                "REFLECTVLM_ORCH_VLM_URL": vlm_url,
                **queue_env,
            }
            if dynamics_url:
                env["REFLECTVLM_ORCH_DYNAMICS_URL"] = dynamics_url
            args = ["--workers", str(self.orchestrator_workers)] if self.orchestrator_workers > 1 else []
            orch_url = self._spawn("orchestrator", ports["orchestrator"], env, args).url
        self.urls = {"orchestrator": orch_url, "sim_workers": sim_urls, "vlm_server": vlm_url if self.vlm else None,
                     "dynamics_server": dynamics_url, "redis": redis_url}
        services = [e.process for e in self.entries if e.process is not None and e.url
                    and e.name not in ("redis", "dagger-worker")]
        try:
            wait_ready(services, self.ready_timeout)
        except (RuntimeError, TimeoutError) as exc:
            raise StackError(str(exc)) from exc
        self.check()  # a DAgger worker that died at start (it has no /readyz)

    def _spawn_dagger_worker(self, k: int, env: dict[str, str]) -> ServiceProcess:
        name = f"up-{k}"
        cmd = [sys.executable, "-m", "orchestrator.cli", "worker", "--name", name]
        log = self.log_dir / f"dagger-worker-{k}.log" if self.log_dir is not None else None
        child_env = {**os.environ, **self.env, **env}
        proc = spawn_process("dagger-worker", cmd, "", log, child_env, new_session=True,
                             die_with_parent=threading.current_thread() is threading.main_thread())
        queue = child_env.get(env_var(WorkerSettings, "queue"), WorkerSettings.model_fields["queue"].default)
        self.entries.append(StackEntry("dagger-worker", None, proc, f"queue {queue}"))
        return proc

    @property
    def processes(self) -> list[ServiceProcess]:
        """The children this stack started, in start order."""
        return [e.process for e in self.entries if e.process is not None]

    def stop(self, timeout: float = 10.0) -> None:
        """Stop every child, in reverse start order (idempotent)."""
        for proc in reversed(self.processes):
            try:
                proc.stop(timeout)
            except Exception:  # keep stopping the others
                proc.process.kill()

    def dead(self) -> list[ServiceProcess]:
        return [p for p in self.processes if not p.alive]

    def check(self) -> None:
        """Raises :class:`StackError` naming every child that has exited."""
        dead = self.dead()
        if dead:
            lines = []
            for proc in dead:
                line = f"{proc.name} ({proc.url}) exited with code {proc.process.returncode}"
                if proc.log_path is not None:
                    line += f"; see {proc.log_path}"
                    tail = log_tail(proc.log_path, 5)
                    if tail:
                        line += "; its log ends:\n" + tail
                lines.append(line)
            raise StackError("\n".join(lines))

    def wait(self, poll_s: float = 0.5) -> None:
        """Block until a child dies (raises :class:`StackError`) or this is interrupted."""
        while True:
            self.check()
            time.sleep(poll_s)

    def table(self) -> str:
        rows = [("service", "url", "pid", "log / note")]
        for e in self.entries:
            pid = str(e.process.process.pid) if e.process is not None else "-"
            detail = e.note or (str(e.process.log_path) if e.process is not None and e.process.log_path else "")
            if e.note and e.process is not None and e.process.log_path:
                detail = f"{e.note}; {e.process.log_path}"
            rows.append((e.name, e.url or "-", pid, detail))
        widths = [max(len(r[i]) for r in rows) for i in range(3)]
        return "\n".join(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:<{widths[2]}}  {r[3]}".rstrip()
                         for r in rows)


def _raise_interrupt(signum: int, _frame: Any) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def run_up(stack: Stack, out=sys.stdout) -> int:
    """Start ``stack``, print its table, wait; Ctrl-C / SIGTERM stops it (exit 0), a dead child too (exit 1)."""
    previous = {sig: signal.signal(sig, _raise_interrupt) for sig in (signal.SIGTERM, signal.SIGINT)}
    code = 0
    try:
        print(f"starting {stack.sim_workers} sim worker(s)" + (", the VLM server" if stack.vlm else "")
              + (", the dynamics server" if stack.dynamics else "")
              + (f", {stack.dagger_workers} DAgger worker(s)" if stack.dagger_workers else "")
              + (", the orchestrator" if stack.orchestrator else "") + " ...", file=out, flush=True)
        started = time.monotonic()
        stack.start()
        print(f"ready in {time.monotonic() - started:.1f} s:\n\n{stack.table()}\n", file=out, flush=True)
        if stack.urls.get("orchestrator"):
            print(f"API docs: {stack.urls['orchestrator']}/docs", file=out)
        print("Ctrl-C stops everything.", file=out, flush=True)
        stack.wait()
    except KeyboardInterrupt:
        print("\nstopping ...", file=out, flush=True)
    except StackError as exc:
        print(f"error: {exc}\nstopping everything ...", file=sys.stderr, flush=True)
        code = 1
    finally:
        for sig in previous:  # a second Ctrl-C must not leave children behind
            signal.signal(sig, signal.SIG_IGN)
        stack.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    print("stopped.", file=out, flush=True)
    return code


__all__ = ["DEFAULT_LOG_DIR", "Stack", "StackEntry", "StackError", "redis_answers", "run_up"]
