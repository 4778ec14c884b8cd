"""The DAgger job queue: rollout jobs in Redis through RQ (DESIGN.md sections 2 and 9).

Why RQ (3.x) and not arq: our jobs are CPU-bound episodes driving synchronous
clients (MuJoCo, torch, httpx), one at a time per process; RQ's worker is exactly
that, plain synchronous Python, whereas arq runs jobs as asyncio coroutines and would
have us wrap every call in a thread. RQ also gives everything this queue needs,
configured here:

* **retries with backoff**: every job carries ``Retry(max=job_retries,
  interval=[b, 2b, 4b, ...])``; a failed attempt is scheduled again, and the
  scheduler step (:meth:`JobQueue.maintain`, run by every worker and by the loop)
  moves it back to the queue when it is due;
* **a time limit per job**: ``job_timeout_s``; past it the attempt fails
  (``JobTimeoutException``) and counts as a retry;
* **at-least-once delivery**: a started job sits in the queue's
  ``StartedJobRegistry`` with a score its worker's heartbeat keeps pushing forward
  (every ``heartbeat_ttl_s / 3``). A worker killed mid-job stops beating; once the
  score is ``heartbeat_ttl_s`` old, RQ's abandoned-job cleanup
  (``StartedJobRegistry.cleanup``, again from :meth:`JobQueue.maintain`) retries the
  job (it goes back to the queue while it has retries left) or moves it to the
  failed registry with ``AbandonedJobError``. RQ's own default would wait for the
  job's whole time limit plus a minute and only clean up every 10 minutes, which is
  why :mod:`orchestrator.dagger.worker` shortens both;
* **failed jobs kept with their error**: ``failure_ttl_s`` (the traceback string is
  the job's latest result);
* **queryable status**: :meth:`JobQueue.status`;
* **no pickle**: queue, jobs, arguments and results use RQ's ``JSONSerializer``
  (RQ defaults to pickle); a job's payload is one JSON object, :class:`RolloutJob`.

Jobs are keyed idempotently by (run, iteration, task, init_seed): the RQ job id is
derived from them and enqueued with ``unique=True`` (an atomic check in Redis), so
enqueueing the same job twice leaves one. Delivery being at least once, the job
itself is idempotent too (:func:`orchestrator.dagger.rollouts.execute_rollout`).

Redis that cannot be reached is a :class:`QueueUnavailable` naming the URL and what
to do, never a bare ``redis`` traceback.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import redis
from redis.exceptions import RedisError
from rq import Queue, Retry
from rq.exceptions import DuplicateJobError, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from ..settings import WorkerSettings
from ..store import redacted_url

JOB_FUNCTION = "orchestrator.dagger.worker.perform_rollout"
JOB_FORMAT_VERSION = 1
_UNSAFE = re.compile(r"[^A-Za-z0-9_\-]")


class QueueUnavailable(RuntimeError):
    """Redis could not be reached (or did not answer in time); the message says where and what to do."""


# ------------------------------------------------------------------------- the job


@dataclass(frozen=True)
class RolloutJob:
    """One DAgger rollout: what a worker needs to run it and where its samples go.

    ``checkpoint`` is the policy (a checkpoint directory) whose proposals the
    learner executes with probability ``p``; ``model_version`` is its version
    (``services.vlm_server.model.checkpoint_version``): a worker asking a VLM server
    refuses to run against another version. ``out_dir`` is the iteration's rollout
    directory (absolute; shared by the loop and every worker).
    """

    run: str
    iteration: int
    task_seed: int
    init_seed: int
    checkpoint: str
    out_dir: str
    p: float = 0.5
    horizon: int = 5
    max_steps: int = 50
    image_size: int = 224
    model_version: str | None = None
    seed: int = 0
    version: int = JOB_FORMAT_VERSION
    coin: str = ""  # what the coins are seeded with beside seed (empty: run); a restored run keeps its export's

    def __post_init__(self) -> None:
        checks = [
            (0.0 <= self.p <= 1.0, f"p must be in [0, 1], got {self.p}"),
            (self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}"),
            (self.max_steps >= 1, f"max_steps must be >= 1, got {self.max_steps}"),
            (self.iteration >= 1, f"iteration must be >= 1, got {self.iteration}"),
            (self.init_seed >= 0 and self.task_seed >= 0, "task_seed and init_seed must be >= 0"),
            (bool(self.run), "run must be a non-empty name"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @property
    def key(self) -> tuple[str, int, int, int]:
        """The idempotency key: (run, iteration, task, init_seed)."""
        return (self.run, self.iteration, self.task_seed, self.init_seed)

    @property
    def job_id(self) -> str:
        """The RQ job id of the key (Redis-safe characters only)."""
        return f"dagger-{_UNSAFE.sub('_', self.run)}-i{self.iteration}-t{self.task_seed}-s{self.init_seed}"

    @property
    def dir_name(self) -> str:
        """The job's directory under ``out_dir`` (one per key)."""
        return f"t{self.task_seed}_s{self.init_seed}"

    @property
    def rng_seed(self) -> int:
        """Seed of the learner/expert coin flips: fixed by the key, so a redelivered job replays."""
        text = f"{self.seed}:{self.coin or self.run}:{self.iteration}:{self.task_seed}:{self.init_seed}"
        return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "big")

    def to_json(self) -> dict:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict) -> RolloutJob:
        """Parse a payload; unknown or missing fields are a ``ValueError`` that lists the expected ones."""
        if not isinstance(data, dict):
            raise ValueError(f"a rollout job is a JSON object, got {type(data).__name__}")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"unknown rollout job field(s) {unknown}; expected {sorted(names)}")
        if data.get("version", JOB_FORMAT_VERSION) != JOB_FORMAT_VERSION:
            raise ValueError(f"rollout job format version {data.get('version')!r}, this worker reads "
                             f"{JOB_FORMAT_VERSION}: upgrade the worker or the loop")
        try:
            return cls(**data)
        except TypeError as exc:
            raise ValueError(f"bad rollout job {data!r}: {exc}") from exc


# ----------------------------------------------------------------------- the queue


def redis_connection(url: str, timeout_s: float) -> redis.Redis:
    """A client with connect and socket timeouts (no hang on a Redis that does not answer)."""
    return redis.Redis.from_url(url, socket_timeout=timeout_s, socket_connect_timeout=timeout_s)


def unavailable(url: str, exc: BaseException) -> QueueUnavailable:
    return QueueUnavailable(
        f"cannot reach Redis at {redacted_url(url)} ({type(exc).__name__}: {exc}); start redis-server there "
        "or point REFLECTVLM_WORKER_REDIS_URL (reflectvlm dagger: --redis-url) at one that runs")


@dataclass
class EnqueueReport:
    """What :meth:`JobQueue.enqueue` did with each job id."""

    new: list[str]
    existing: list[str]
    replaced: list[str]


@dataclass
class JobState:
    """One job as Redis knows it (``status`` is ``missing`` when Redis has no such job)."""

    job_id: str
    status: str
    error: str | None = None
    result: Any = None
    retries_left: int | None = None
    enqueued_at: str | None = None
    started_at: str | None = None
    ended_at: str | None = None
    worker: str | None = None

    def to_json(self) -> dict:
        return asdict(self)


MISSING = "missing"
TERMINAL_FAILURES = (JobStatus.FAILED.value, JobStatus.STOPPED.value, JobStatus.CANCELED.value)


def _iso(value) -> str | None:
    return value.isoformat() if value is not None else None


class JobQueue:
    """The rollout queue over one Redis: enqueue idempotently, query, maintain.

    Every method raises :class:`QueueUnavailable` when Redis cannot be reached."""

    def __init__(self, settings: WorkerSettings, connection: redis.Redis | None = None):
        self.settings = settings
        self.url = settings.redis_url
        self.connection = connection or redis_connection(settings.redis_url, settings.redis_timeout_s)
        self.queue = Queue(settings.queue, connection=self.connection, serializer=JSONSerializer)
        self._rq_scheduler = None

    # -- enqueue ----------------------------------------------------------------

    def _enqueue_one(self, job: RolloutJob) -> Job:
        s = self.settings
        return self.queue.enqueue_call(
            JOB_FUNCTION,
            args=[job.to_json()],
            job_id=job.job_id,
            unique=True,
            timeout=s.job_timeout_s,
            result_ttl=s.result_ttl_s,
            failure_ttl=s.failure_ttl_s,
            retry=Retry(max=s.job_retries, interval=s.retry_intervals()),
            description=f"dagger rollout run={job.run} iteration={job.iteration} task={job.task_seed} "
                        f"init_seed={job.init_seed}",
            meta={"key": list(job.key)},
        )

    def enqueue(self, jobs: Iterable[RolloutJob], replace: Iterable[str] = ()) -> EnqueueReport:
        """Enqueue each job unless a job with its id exists. Ids in ``replace`` are
        deleted first when they exist (a failed job to run afresh with all its retries,
        or a finished one whose output went missing)."""
        report = EnqueueReport([], [], [])
        replace = set(replace)
        try:
            for job in jobs:
                if job.job_id in replace:
                    existing = self._fetch(job.job_id)
                    if existing is not None:
                        existing.delete()
                        self._enqueue_one(job)
                        report.replaced.append(job.job_id)
                        continue
                try:
                    self._enqueue_one(job)
                    report.new.append(job.job_id)
                except DuplicateJobError:
                    report.existing.append(job.job_id)
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc
        return report

    # -- query ------------------------------------------------------------------

    def _fetch(self, job_id: str) -> Job | None:
        try:
            return Job.fetch(job_id, connection=self.connection, serializer=JSONSerializer)
        except NoSuchJobError:
            return None

    def _state(self, job_id: str, job: Job | None) -> JobState:
        if job is None:
            return JobState(job_id, MISSING)
        status = job.get_status(refresh=False)
        status = status.value if status is not None else MISSING
        error = result = None
        if status in TERMINAL_FAILURES or status == JobStatus.FINISHED.value:
            latest = job.latest_result()
            if latest is not None:
                if latest.type == latest.Type.SUCCESSFUL:
                    result = latest.return_value
                else:
                    error = latest.exc_string
        return JobState(job_id, status, error, result, job.retries_left, _iso(job.enqueued_at),
                        _iso(job.started_at), _iso(job.ended_at), job.worker_name)

    def status(self, job_id: str) -> JobState:
        """The job's status (queued, started, scheduled, finished, failed, ... or missing),
        its error when it failed, its result when it finished."""
        try:
            return self._state(job_id, self._fetch(job_id))
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc

    def statuses(self, job_ids: Sequence[str]) -> dict[str, JobState]:
        try:
            jobs = Job.fetch_many(list(job_ids), connection=self.connection, serializer=JSONSerializer)
            return {job_id: self._state(job_id, job) for job_id, job in zip(job_ids, jobs, strict=True)}
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc

    def counts(self) -> dict[str, int]:
        """Jobs by registry: queued, started, scheduled, failed, finished."""
        q = self.queue
        try:
            return {"queued": q.count, "started": q.started_job_registry.count,
                    "scheduled": q.scheduled_job_registry.count, "failed": q.failed_job_registry.count,
                    "finished": q.finished_job_registry.count}
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc

    def failed(self) -> list[JobState]:
        """Every job kept as failed, with its error."""
        try:
            ids = self.queue.failed_job_registry.get_job_ids()
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc
        return list(self.statuses(ids).values()) if ids else []

    def workers(self) -> int:
        """Workers registered on this queue right now."""
        from rq import Worker

        try:
            return Worker.count(queue=self.queue)
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc

    def ping(self) -> None:
        try:
            self.connection.ping()
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc

    # -- maintenance --------------------------------------------------------------

    def maintain(self) -> None:
        """RQ's two periodic duties, which RQ leaves to long-running workers:
        abandoned jobs (their heartbeat expired) are retried or failed, and retries
        that are due move from the scheduled registry back to the queue. Both take
        a lock in Redis, so any number of processes may call this."""
        try:
            StartedJobRegistry(self.queue.name, connection=self.connection, serializer=JSONSerializer).cleanup()
            scheduler = self._scheduler()
            if scheduler.acquire_locks():
                try:
                    scheduler.enqueue_scheduled_jobs()
                finally:
                    scheduler.release_locks()
        except RedisError as exc:
            raise unavailable(self.url, exc) from exc

    def _scheduler(self):
        if self._rq_scheduler is None:
            from rq.scheduler import RQScheduler

            # WARNING: RQ logs every lock it takes at INFO, and this runs every few seconds
            self._rq_scheduler = RQScheduler([self.queue.name], connection=self.connection, serializer=JSONSerializer,
                                             logging_level="WARNING")
        return self._rq_scheduler

    def close(self) -> None:
        self.connection.close()


class QueueCollector:
    """The DAgger queue on a ``/metrics`` page, read from Redis at each scrape:
    ``reflectvlm_dagger_jobs{state}`` (queued, started, scheduled, failed, finished)
    and ``reflectvlm_dagger_queue_up`` (0 while Redis cannot be reached)."""

    def __init__(self, settings: WorkerSettings) -> None:
        self.settings = settings
        self._queue: JobQueue | None = None

    def _families(self) -> tuple[Any, Any]:
        from prometheus_client.core import GaugeMetricFamily

        jobs = GaugeMetricFamily("reflectvlm_dagger_jobs", f"DAgger rollout jobs in queue {self.settings.queue!r}, "
                                 "by state", labels=["state"])
        up = GaugeMetricFamily("reflectvlm_dagger_queue_up", "1 when the DAgger queue's Redis answered this scrape")
        return jobs, up

    def describe(self) -> Iterable[Any]:  # registration must not call Redis
        return self._families()

    def collect(self) -> Iterable[Any]:
        jobs, up = self._families()
        try:
            if self._queue is None:
                self._queue = JobQueue(self.settings)
            counts = self._queue.counts()
        except (QueueUnavailable, RedisError):
            up.add_metric([], 0)
        else:
            up.add_metric([], 1)
            for state, count in counts.items():
                jobs.add_metric([state], count)
        return [jobs, up]


__all__ = [
    "EnqueueReport",
    "JOB_FUNCTION",
    "JobQueue",
    "JobState",
    "MISSING",
    "QueueCollector",
    "QueueUnavailable",
    "RolloutJob",
    "TERMINAL_FAILURES",
    "redis_connection",
]
