"""Dynamic batching of score requests: concurrent ``/v1/propose`` and ``/v1/reflect``
calls run as ONE ``policy.score([...])`` forward pass.

One background task owns the loop: it takes the first waiting request, waits up to
``max_wait_ms`` for more (at most ``max_batch_size``), runs the batch in a worker
thread and resolves each request's future. While a batch runs, new requests queue
up and form the next batch, so under load batches fill without any waiting. The
queue is bounded: when it is full :meth:`Batcher.submit` raises :class:`QueueFull`
at once (the route answers 503 with ``Retry-After``) instead of letting latency grow
without bound.

The policy is read per batch through a callable, so a checkpoint swapped in by
``/admin/reload`` serves the next batch, and every result says which model scored
it. A batch that raises is retried request by request, so one bad request fails
alone and the loop keeps running. Knows nothing about HTTP.

The batcher is generic over what a batch runs: ``run(model, requests)`` (default
``model.score(requests)``) returns one answer per request, and ``name`` /
``metrics_prefix`` say whose queue it is (the dynamics server batches
``/v1/imagine`` steps with the same class). It is generic over the request type
too (``Batcher[ScoreRequest]`` for the VLM), so it imports nothing of any model.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Generic, Protocol, TypeVar

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

logger = logging.getLogger("reflectvlm.batching")

Ranked = list[tuple[str, float]]
BATCH_SIZE_BUCKETS = (1, 2, 3, 4, 6, 8, 12, 16, 24, 32, 48, 64, 128, 256)
BATCH_SECONDS_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0)

RequestT = TypeVar("RequestT")  # what one submitter asks (the VLM's ``ScoreRequest``)
RequestT_contra = TypeVar("RequestT_contra", contravariant=True)


class Scorer(Protocol[RequestT_contra]):
    """What the batcher needs of a policy (``VLMPolicy`` meets it as a
    ``Scorer[ScoreRequest]``)."""

    model_version: str

    def score(self, requests: Sequence[RequestT_contra]) -> list[Ranked]: ...


class BatcherError(RuntimeError):
    """Base of the errors a submitter gets that are not the model's own."""


class QueueFull(BatcherError):
    """The bounded queue is full: try again after ``retry_after`` seconds."""

    def __init__(self, depth: int, limit: int, retry_after: int, name: str = "VLM") -> None:
        super().__init__(
            f"the {name} request queue is full ({depth} waiting, at most {limit}): retry after {retry_after}s"
        )
        self.depth = depth
        self.limit = limit
        self.retry_after = retry_after


class BatcherStopped(BatcherError):
    """The batcher is not running (not started yet, or shutting down)."""


class NoPolicy(BatcherError):
    """No policy is loaded to score with."""


@dataclass(frozen=True)
class ScoreResult:
    ranked: Ranked  # every candidate, best first (with a custom ``run``: its answer for this request)
    model_version: str
    batch_size: int  # how many requests shared the forward pass
    queued_s: float  # time from submit until its batch started

    @property
    def value(self) -> Any:
        """The batch function's answer for this request (``ranked`` for the VLM)."""
        return self.ranked


def _score(policy: Scorer[RequestT], requests: Sequence[RequestT]) -> list[Any]:
    return policy.score(requests)


@dataclass
class _Item(Generic[RequestT]):
    request: RequestT
    future: asyncio.Future
    enqueued: float = field(default_factory=time.perf_counter)


class BatcherMetrics:
    def __init__(self, registry: CollectorRegistry | None, prefix: str = "reflectvlm_vlm") -> None:
        registry = registry if registry is not None else CollectorRegistry()
        self.batch_size = Histogram(
            f"{prefix}_batch_size", "score requests per forward pass", buckets=BATCH_SIZE_BUCKETS, registry=registry
        )
        self.batch_seconds = Histogram(
            f"{prefix}_batch_seconds", "wall time of one batched forward pass", buckets=BATCH_SECONDS_BUCKETS,
            registry=registry,
        )
        self.queue_depth = Gauge(f"{prefix}_queue_depth", "score requests waiting for a batch", registry=registry)
        self.queue_wait = Histogram(
            f"{prefix}_queue_wait_seconds", "time a score request waited before its batch started",
            buckets=BATCH_SECONDS_BUCKETS, registry=registry,
        )
        self.rejected = Counter(
            f"{prefix}_queue_rejected", "score requests refused because the queue was full", registry=registry
        )
        self.batch_errors = Counter(f"{prefix}_batch_errors", "forward passes that raised", registry=registry)


class Batcher(Generic[RequestT]):
    """Collects concurrent requests (the VLM's ``ScoreRequest``s) into batched
    ``score`` calls.

    ``policy`` returns the policy to use now (``None`` when none is loaded). ``run``
    replaces ``policy.score`` (any ``(model, requests) -> answers`` callable); ``name``
    goes into messages and ``metrics_prefix`` names the metrics. Use as
    ``await batcher.start()`` ... ``await batcher.stop()`` inside a running loop
    (an app's lifespan), or ``async with batcher:``.
    """

    def __init__(
        self,
        policy: Callable[[], Scorer[RequestT] | None],
        *,
        max_batch_size: int = 16,
        max_wait_ms: float = 5.0,
        max_queue: int = 256,
        registry: CollectorRegistry | None = None,
        run: Callable[[Any, Sequence[Any]], list[Any]] | None = None,
        name: str = "VLM",
        metrics_prefix: str = "reflectvlm_vlm",
    ) -> None:
        if max_batch_size < 1 or max_queue < 1 or max_wait_ms < 0:
            raise ValueError(
                f"need max_batch_size >= 1, max_queue >= 1, max_wait_ms >= 0; got {max_batch_size}, {max_queue}, "
                f"{max_wait_ms}"
            )
        self._policy = policy
        self.max_batch_size = max_batch_size
        self.max_wait_s = max_wait_ms / 1000.0
        self.max_queue = max_queue
        self._call = run or _score
        self.name = name
        self.metrics = BatcherMetrics(registry, metrics_prefix)
        self._queue: asyncio.Queue[_Item[RequestT]] | None = None
        self._task: asyncio.Task | None = None
        self._last_batch_s = 0.05
        self.batches_run = 0

    # ------------------------------------------------------------------ lifecycle
    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    async def start(self) -> None:
        if self.running:
            return
        self._queue = asyncio.Queue(maxsize=self.max_queue)
        self._task = asyncio.create_task(self._loop(), name=f"{name_slug(self.name)}-batcher")

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
        queue = self._queue
        while queue is not None and not queue.empty():
            item = queue.get_nowait()
            if not item.future.done():
                item.future.set_exception(BatcherStopped(f"the {self.name} server is shutting down"))
        self.metrics.queue_depth.set(0)

    async def __aenter__(self) -> Batcher[RequestT]:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def depth(self) -> int:
        return self._queue.qsize() if self._queue is not None else 0

    # ------------------------------------------------------------------ submit
    async def submit(self, request: RequestT) -> ScoreResult:
        """Queue ``request`` and wait for its batch. Raises :class:`QueueFull` at
        once when the queue is full, :class:`BatcherStopped` when not running, and
        whatever the policy raised for this request."""
        if not self.running or self._queue is None:
            raise BatcherStopped(
                f"the {self.name} batcher is not running (the server is starting or stopping)")
        future = asyncio.get_running_loop().create_future()
        try:
            self._queue.put_nowait(_Item(request, future))
        except asyncio.QueueFull:
            self.metrics.rejected.inc()
            raise QueueFull(self._queue.qsize(), self.max_queue, self.retry_after(), self.name) from None
        self.metrics.queue_depth.set(self._queue.qsize())
        return await future

    def retry_after(self) -> int:
        """Seconds until the queue has likely drained (at least 1)."""
        batches = math.ceil(max(1, self.depth) / self.max_batch_size) + 1
        return max(1, math.ceil(batches * self._last_batch_s))

    # ------------------------------------------------------------------ loop
    async def _collect(self) -> list[_Item[RequestT]]:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        batch = [await self._queue.get()]
        deadline = loop.time() + self.max_wait_s
        while len(batch) < self.max_batch_size:
            try:
                batch.append(self._queue.get_nowait())
                continue
            except asyncio.QueueEmpty:
                pass
            remaining = deadline - loop.time()
            if remaining <= 0:
                break
            try:
                batch.append(await asyncio.wait_for(self._queue.get(), remaining))
            except TimeoutError:
                break
        self.metrics.queue_depth.set(self._queue.qsize())
        return [item for item in batch if not item.future.done()]  # drop requests whose caller went away

    async def _loop(self) -> None:
        while True:
            batch = await self._collect()
            if not batch:
                continue
            try:
                await self._run(batch)
            except asyncio.CancelledError:
                for item in batch:
                    if not item.future.done():
                        item.future.set_exception(BatcherStopped(f"the {self.name} server is shutting down"))
                raise
            except Exception:  # never let the loop die; _run resolves every future itself
                logger.exception("unexpected error in the batching loop")
                for item in batch:
                    if not item.future.done():
                        item.future.set_exception(BatcherError("internal error in the batching loop"))

    async def _run(self, batch: list[_Item[RequestT]]) -> None:
        policy = self._policy()
        if policy is None:
            for item in batch:
                if not item.future.done():
                    item.future.set_exception(NoPolicy(f"no {self.name} checkpoint is loaded"))
            return
        started = time.perf_counter()
        for item in batch:
            self.metrics.queue_wait.observe(started - item.enqueued)
        self.metrics.batch_size.observe(len(batch))
        requests = [item.request for item in batch]
        try:
            ranked = await asyncio.to_thread(self._call, policy, requests)
            if len(ranked) != len(requests):
                raise RuntimeError(f"the batch returned {len(ranked)} results for {len(requests)} requests")
            outcomes: list[Ranked | BaseException] = list(ranked)
        except Exception as exc:
            self.metrics.batch_errors.inc()
            if len(batch) == 1:
                outcomes = [exc]
            else:  # isolate the request(s) at fault: score one by one
                logger.warning("a batch of %d failed (%s); scoring its requests one by one", len(batch), exc)
                outcomes = []
                for request in requests:
                    try:
                        outcomes.append((await asyncio.to_thread(self._call, policy, [request]))[0])
                    except Exception as single:
                        outcomes.append(single)
        elapsed = time.perf_counter() - started
        self._last_batch_s = elapsed
        self.batches_run += 1
        self.metrics.batch_seconds.observe(elapsed)
        for item, outcome in zip(batch, outcomes, strict=True):
            if item.future.done():
                continue
            if isinstance(outcome, BaseException):
                item.future.set_exception(outcome)
            else:
                item.future.set_result(
                    ScoreResult(outcome, policy.model_version, len(batch), started - item.enqueued)
                )


def name_slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name.lower())


__all__ = [
    "Batcher",
    "BatcherError",
    "BatcherStopped",
    "NoPolicy",
    "QueueFull",
    "ScoreResult",
    "Scorer",
]
