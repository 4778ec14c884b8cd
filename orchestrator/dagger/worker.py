"""``reflectvlm worker``: a process that pulls DAgger rollout jobs from Redis and runs
them (DESIGN.md sections 2 and 9; the queue itself is :mod:`orchestrator.dagger.jobs`).

Each worker process keeps one simulator and one policy between jobs: the simulator
over HTTP (``REFLECTVLM_WORKER_SIM_URLS``) or in process (MuJoCo in this process),
the learner over HTTP (``REFLECTVLM_WORKER_VLM_URL``) or the job's checkpoint loaded
in process. A job is one episode (:func:`orchestrator.dagger.rollouts.execute_rollout`).

The RQ worker class is :class:`RolloutWorker`, RQ's ``SimpleWorker`` (the job runs in
the worker process itself, so the simulator, its EGL context and the model are built
once, not in a fork per job) with what at-least-once delivery needs on top:

* a maintenance thread that, while a job runs, sends its heartbeat every
  ``heartbeat_ttl_s / 3`` with a TTL of ``heartbeat_ttl_s`` (``SimpleWorker`` would
  send none, and register the job for its whole time limit plus a minute), and every
  ``maintenance_interval_s`` runs :meth:`orchestrator.dagger.jobs.JobQueue.maintain`
  (abandoned jobs are retried; due retries go back to the queue). A worker killed
  mid-job stops beating, and another worker's thread (or the loop) hands its job out
  again ``heartbeat_ttl_s`` later;
* Redis going away is survived: :func:`run_worker` waits for Redis with exponential
  backoff (``reconnect_max_s``), saying so in the log, and starts the work loop
  again; a job that finished while Redis was gone keeps its samples on disk (they
  are written before RQ records the outcome), and its redelivery finds them complete.
  With ``redis_give_up_s`` set, a worker that cannot reach Redis that long exits with
  status 3.

``--burst`` quits once the queue is empty (RQ's meaning).
"""

from __future__ import annotations

import faulthandler
import logging
import os
import signal
import socket
import threading
import time
import uuid
from typing import Any

from redis.exceptions import RedisError
from rq.job import Job
from rq.serializers import JSONSerializer
from rq.worker import SimpleWorker, WorkerStatus

from services.common.settings import load_settings

from ..roles import Roles, RoleSources
from ..settings import WorkerSettings
from ..store import redacted_url
from .jobs import JobQueue, QueueUnavailable, RolloutJob, redis_connection

logger = logging.getLogger("reflectvlm.worker")
EXIT_OK, EXIT_GAVE_UP = 0, 3


# ------------------------------------------------------------------ the job's tools


class RolloutContext:
    """What one worker process keeps between jobs: the simulator and the policy (the
    VLM server when configured, else each job's checkpoint in process, loaded again
    only when the checkpoint or its version changes)."""

    def __init__(self, settings: WorkerSettings):
        self.settings = settings
        self._roles = self._new_roles()

    def _new_roles(self) -> Roles:
        s = self.settings
        return Roles(RoleSources(sim_urls=tuple(s.sim_urls), vlm_urls=(s.vlm_url,) if s.vlm_url else (),
                                 in_process=frozenset({"sim", "policy"}), torch_threads=s.torch_threads,
                                 sim_cache_size=s.sim_cache_size, call_options=s.client_options()))

    def sim(self) -> Any:
        return self._roles.sim()

    def policy(self, job: RolloutJob) -> Any:
        """The learner of ``job``."""
        return self._roles.policy(job.checkpoint, job.model_version)

    def close(self) -> None:
        self._roles.close()
        self._roles = self._new_roles()  # a context asked again after closing builds anew


_context: RolloutContext | None = None


def _current_context() -> RolloutContext:
    global _context
    if _context is None:  # a plain `rq worker` process: settings from the environment
        _context = RolloutContext(load_settings(WorkerSettings))
    return _context


def perform_rollout(payload: dict) -> dict:
    """The job function RQ calls (``orchestrator.dagger.jobs.JOB_FUNCTION``): one rollout
    job, by its JSON payload; returns its outcome (JSON)."""
    from .rollouts import execute_rollout

    job = RolloutJob.from_json(payload)
    ctx = _current_context()
    policy = ctx.policy(job) if job.p > 0 else None
    outcome = execute_rollout(job, ctx.sim(), policy, ctx.settings.step_delay_s)
    logger.info("job %s %s: %d steps, success %s, %d samples, %d learner steps (%.1f s)", job.job_id,
                outcome.status, outcome.steps, outcome.success, outcome.samples, outcome.learner_steps,
                outcome.wall_s)
    return outcome.to_json()


# ------------------------------------------------------------------------ the worker


class RolloutWorker(SimpleWorker):
    """RQ's ``SimpleWorker`` with short heartbeats and a maintenance thread (see the
    module docstring)."""

    def __init__(self, *args: Any, settings: WorkerSettings, **kwargs: Any):
        kwargs.setdefault("serializer", JSONSerializer)
        kwargs.setdefault("maintenance_interval", max(1, int(settings.maintenance_interval_s)))
        kwargs.setdefault("worker_ttl", settings.worker_ttl_s)
        super().__init__(*args, **kwargs)
        self.settings = settings
        self.heartbeat_ttl = settings.heartbeat_ttl_s
        self.job_queue = JobQueue(settings, connection=self.connection)
        self._running: tuple[Job, Any] | None = None
        self._beat_lock = threading.Lock()
        self._halt = threading.Event()
        self._thread: threading.Thread | None = None
        self.stop_signalled = False

    def get_heartbeat_ttl(self, job: Job, working_time: float = 0.0) -> int:
        return self.heartbeat_ttl

    def subscribe(self) -> None:
        """No pubsub command channel (RQ's ``send_shutdown_command`` and friends): its
        thread blocks on Redis for a minute at a time and, around a Redis outage, made
        shutdown hang. Stop a worker with SIGTERM (warm) or a second SIGTERM (cold)."""

    # the maintenance thread ------------------------------------------------------

    def bootstrap(self, *args: Any, **kwargs: Any) -> None:
        super().bootstrap(*args, **kwargs)
        self._halt.clear()
        self._thread = threading.Thread(target=self._maintain, name="rq-maintenance", daemon=True)
        self._thread.start()

    def _maintain(self) -> None:
        beat_every = max(0.2, self.heartbeat_ttl / 3)
        tick = min(beat_every, self.settings.maintenance_interval_s, 1.0)
        next_beat = next_maintenance = 0.0
        lost_since: float | None = None
        while not self._halt.wait(tick):
            now = time.monotonic()
            try:
                with self._beat_lock:
                    running = self._running
                    if running is not None and now >= next_beat:
                        self.maintain_heartbeats(*running)
                        next_beat = now + beat_every
                if now >= next_maintenance:
                    self.job_queue.maintain()
                    next_maintenance = now + self.settings.maintenance_interval_s
                if lost_since is not None:
                    logger.warning("Redis at %s answers again (after %.0f s)", redacted_url(self.settings.redis_url),
                                   now - lost_since)
                    lost_since = None
            except (RedisError, QueueUnavailable) as exc:
                if lost_since is None:
                    lost_since = now
                    logger.warning("heartbeat/maintenance: Redis at %s unreachable (%s: %s); a running job goes on "
                                   "and its samples are kept on disk; retrying", redacted_url(self.settings.redis_url),
                                   type(exc).__name__, exc)
            except Exception:  # a bug here must not take the worker down; say so
                logger.exception("the maintenance thread hit an unexpected error; it goes on")

    def teardown(self) -> None:
        self._halt.set()
        if self._thread is not None:
            self._thread.join(5)
        try:
            super().teardown()
        except RedisError as exc:
            logger.warning("could not deregister from Redis (%s: %s)", type(exc).__name__, exc)

    # jobs --------------------------------------------------------------------------

    def execute_job(self, job: Job, queue: Any) -> None:
        try:
            execution = self.prepare_execution(job)
            with self._beat_lock:
                self._running = (job, execution)
            try:
                self.perform_job(job, queue, execution)
            finally:
                with self._beat_lock:
                    self._running = None
            self.set_state(WorkerStatus.IDLE)
        except RedisError as exc:
            # RQ could not record the outcome (or the start): the samples, if the job got that far, are on
            # disk; Redis will see the job's heartbeat expire and hand it out again, and that delivery finds
            # the job complete. Wait here rather than let the work loop quit.
            logger.warning("lost Redis while running job %s (%s: %s); if the job finished, its samples are on disk "
                           "and its redelivery will find them", job.id, type(exc).__name__, exc)
            if not wait_for_redis(self.settings, self._halt_requested):
                self._stop_requested = True

    def _halt_requested(self) -> bool:
        return bool(self._stop_requested or self.stop_signalled)

    def request_stop(self, signum: Any, frame: Any) -> None:
        """SIGINT/SIGTERM: RQ's warm shutdown (an idle worker stops at once, a busy one
        after its job); remembered so :func:`run_worker` does not start again."""
        self.stop_signalled = True
        super().request_stop(signum, frame)


# -------------------------------------------------------------------------- the loop


def wait_for_redis(settings: WorkerSettings, stop: Any = lambda: False) -> bool:
    """Block until Redis answers, logging each failed attempt and the next delay
    (doubling up to ``reconnect_max_s``); ``False`` when ``stop()`` turned true or
    ``redis_give_up_s`` passed."""
    url = redacted_url(settings.redis_url)
    client = redis_connection(settings.redis_url, min(settings.redis_timeout_s, 5.0))
    delay, started, failures = 0.5, time.monotonic(), 0
    try:
        while True:
            try:
                client.ping()
                if failures:
                    logger.warning("Redis at %s answers again after %.0f s", url, time.monotonic() - started)
                return True
            except RedisError as exc:
                failures += 1
                waited = time.monotonic() - started
                if settings.redis_give_up_s and waited >= settings.redis_give_up_s:
                    logger.error("Redis at %s unreachable for %.0f s (%s: %s); giving up "
                                 "(REFLECTVLM_WORKER_REDIS_GIVE_UP_S=%s)", url, waited, type(exc).__name__, exc,
                                 settings.redis_give_up_s)
                    return False
                logger.warning("Redis at %s unreachable (%s: %s); retrying in %.1f s", url, type(exc).__name__, exc,
                               delay)
            deadline = time.monotonic() + delay
            while time.monotonic() < deadline:
                if stop():
                    return False
                time.sleep(min(0.1, max(0.0, deadline - time.monotonic())))
            delay = min(delay * 2, settings.reconnect_max_s)
    finally:
        client.close()


def _configure_logging(level: str) -> None:
    from services.common.http import configure_logging

    configure_logging(level, json_lines=False)


def run_worker(settings: WorkerSettings, burst: bool = False, name: str | None = None) -> int:
    """The worker process's main: returns the exit status (0, or 3 when it gave up on Redis)."""
    global _context
    _configure_logging(settings.log_level)
    faulthandler.register(signal.SIGUSR1, all_threads=True)  # `kill -USR1 <pid>`: every thread's stack to stderr
    base = name or f"{socket.gethostname()}.{os.getpid()}"
    stop = threading.Event()

    def request_stop(signum: int, _frame: Any) -> None:
        logger.info("worker %s: %s, stopping", base, signal.Signals(signum).name)
        stop.set()

    _context = RolloutContext(settings)
    where = (f"sim {', '.join(settings.sim_urls)}" if settings.sim_urls else "sim in process") + ", " + (
        f"VLM {settings.vlm_url}" if settings.vlm_url else "VLM in process (each job's checkpoint)")
    logger.info("worker %s: queue %s on %s (%s)%s", base, settings.queue, redacted_url(settings.redis_url), where,
                ", burst" if burst else "")
    try:
        while True:
            for sig in (signal.SIGINT, signal.SIGTERM):  # RQ's work loop installs its own; these cover the waits
                signal.signal(sig, request_stop)
            if not wait_for_redis(settings, stop.is_set):
                return EXIT_OK if stop.is_set() else EXIT_GAVE_UP
            connection = redis_connection(settings.redis_url, settings.redis_timeout_s)
            worker = RolloutWorker([settings.queue], name=f"{base}.{uuid.uuid4().hex[:6]}", connection=connection,
                                   settings=settings)
            try:
                worker.work(burst=burst, logging_level=settings.log_level.upper())
            except RedisError as exc:
                logger.warning("worker %s: lost Redis (%s: %s); reconnecting", base, type(exc).__name__, exc)
                continue
            finally:
                connection.close()
            if worker.stop_signalled or worker._stop_requested or stop.is_set():
                return EXIT_OK
            if burst:
                try:
                    left = JobQueue(settings).counts()
                except QueueUnavailable as exc:
                    logger.warning("worker %s: %s; reconnecting", base, exc)
                    continue
                if left["queued"] == 0:
                    logger.info("worker %s: the queue is empty, done (burst)", base)
                    return EXIT_OK
            logger.warning("worker %s: RQ's work loop ended (see the lines above); starting it again", base)
    finally:
        if _context is not None:
            _context.close()


__all__ = ["RolloutContext", "RolloutWorker", "perform_rollout", "run_worker", "wait_for_redis"]
