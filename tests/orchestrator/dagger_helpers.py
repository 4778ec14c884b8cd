"""Shared pieces of the DAgger tests: a tiny checkpoint, Redis on a test db with its
own key token (cleaned up), worker processes, a private redis-server."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
import uuid
from collections.abc import Callable
from pathlib import Path

import pytest
import redis

from orchestrator import up
from orchestrator.settings import WorkerSettings

_BASE = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0").rsplit("/", 1)[0]
REDIS_DB_URL = f"{_BASE}/11"  # the DAgger tests' db; every key they make carries a per-test token
REPO = Path(__file__).resolve().parents[2]


def redis_answers(url: str = REDIS_DB_URL) -> bool:
    return up.redis_answers(url)


needs_redis = pytest.mark.skipif(not redis_answers(), reason=f"no Redis answers at {REDIS_DB_URL}")


def tiny_checkpoint(path: Path) -> Path:
    from tests.fixtures import save_tiny_vlm

    return save_tiny_vlm(path)


def expert_rollout(out_dir: Path, task_seed: int, init_seed: int = 0, iteration: int = 1, checkpoint: str = "none",
                   run: str = "expert", max_steps: int = 3) -> Path:
    """One DAgger job with p = 0 (the expert acts; no policy needed) run in process into
    ``out_dir``; its directory (collect's layout plus the job's files)."""
    from orchestrator.dagger.jobs import RolloutJob
    from orchestrator.dagger.rollouts import execute_rollout, job_path
    from services.sim_worker.simulator import Simulator

    job = RolloutJob(run=run, iteration=iteration, task_seed=task_seed, init_seed=init_seed, checkpoint=checkpoint,
                     out_dir=str(out_dir), p=0.0, horizon=2, max_steps=max_steps, image_size=64)
    sim = Simulator(cache_size=1)
    try:
        execute_rollout(job, sim, None)
    finally:
        sim.close()
    return job_path(job)


def token() -> str:
    return f"t{uuid.uuid4().hex[:8]}"


def settings_for(tok: str, redis_url: str = REDIS_DB_URL, **overrides) -> WorkerSettings:
    base = dict(redis_url=redis_url, queue=f"dagger-{tok}", heartbeat_ttl_s=2, maintenance_interval_s=0.5,
                retry_backoff_s=1, job_retries=3, worker_ttl_s=20, torch_threads=1, reconnect_max_s=1.0,
                redis_timeout_s=2.0)
    base.update(overrides)
    return WorkerSettings(**base)


def cleanup_redis(tok: str, url: str = REDIS_DB_URL) -> None:
    client = redis.Redis.from_url(url)
    try:
        for key in client.scan_iter(f"*{tok}*"):
            client.delete(key)
        for key in client.scan_iter("rq:workers*"):
            if client.type(key) == b"set":
                for member in client.smembers(key):
                    if tok.encode() in member:
                        client.srem(key, member)
        client.srem("rq:queues", *[m for m in client.smembers("rq:queues") if tok.encode() in m] or [b"-"])
    except redis.RedisError:
        pass
    finally:
        client.close()


class WorkerProcess:
    """``reflectvlm worker`` as a child in its own process group (so a SIGKILL takes it all)."""

    def __init__(self, settings: WorkerSettings, name: str, log: Path, burst: bool = False,
                 extra_env: dict[str, str] | None = None):
        env = dict(os.environ, **settings.to_env(), MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"),
                   **(extra_env or {}))
        cmd = [sys.executable, "-m", "orchestrator.cli", "worker", "--name", name] + (["--burst"] if burst else [])
        self.log = log
        log.parent.mkdir(parents=True, exist_ok=True)
        self._out = open(log, "ab")
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT, env=env, cwd=REPO,
                                     start_new_session=True)

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def kill(self) -> None:
        if self.alive:
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(10)

    def stop(self, timeout: float = 15.0) -> int:
        if self.alive:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.kill(self.proc.pid, signal.SIGUSR1)  # the stacks go to the log, for the failure message
                time.sleep(1.0)
                self.kill()
        self._out.close()
        return self.proc.returncode

    def text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""


class RedisServer:
    """A private, non-persistent redis-server on ``port`` (killed and restarted by tests)."""

    def __init__(self, port: int, log: Path):
        self.port = port
        self.log = log
        self.proc: subprocess.Popen | None = None
        self.url = f"redis://127.0.0.1:{port}/0"

    def start(self) -> None:
        binary = shutil.which("redis-server")
        assert binary, "redis-server is not installed"
        self.proc = subprocess.Popen([binary, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no"], stdout=open(self.log, "ab"), stderr=subprocess.STDOUT)
        wait_until(self._answers, 10, "private redis-server to answer")

    def _answers(self) -> bool:
        return up.redis_answers(f"redis://127.0.0.1:{self.port}/0", timeout=0.5)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


def wait_until(predicate: Callable[[], object], timeout: float, what: str, every: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(every)
    raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
