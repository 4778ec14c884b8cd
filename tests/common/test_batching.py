"""The batcher on its own, with small fake policies (no torch): requests share
forward passes, a full queue refuses at once, a failing request fails alone, the
policy is read per batch, and stopping fails what waits."""

from __future__ import annotations

import asyncio
import threading
import time
from dataclasses import dataclass

import pytest
from prometheus_client import CollectorRegistry

from services.common.batching import Batcher, BatcherStopped, NoPolicy, QueueFull


@dataclass
class Req:  # stands in for ScoreRequest: the batcher never looks inside
    value: int
    bad: bool = False


class FakePolicy:
    """Scores candidates ``a``/``b`` from the request's value; counts calls."""

    def __init__(self, version: str = "fake@1", delay: float = 0.0) -> None:
        self.model_version = version
        self.delay = delay
        self.calls: list[int] = []
        self._lock = threading.Lock()

    def score(self, requests):
        with self._lock:
            self.calls.append(len(requests))
            if self.delay:
                time.sleep(self.delay)
            if any(r.bad for r in requests):
                raise ValueError("bad request in batch")
            return [sorted([("a", -float(r.value)), ("b", -1.0)], key=lambda x: -x[1]) for r in requests]


def run(coro):
    return asyncio.run(asyncio.wait_for(coro, 20))


def test_concurrent_requests_share_forward_passes() -> None:
    policy = FakePolicy(delay=0.05)
    registry = CollectorRegistry()

    async def main():
        async with Batcher(lambda: policy, max_batch_size=8, max_wait_ms=50, registry=registry) as batcher:
            results = await asyncio.gather(*(batcher.submit(Req(i)) for i in range(8)))
            return results, batcher.batches_run

    results, batches = run(main())
    assert sum(policy.calls) == 8 and len(policy.calls) < 8, policy.calls
    assert batches == len(policy.calls)
    for i, result in enumerate(results):
        assert dict(result.ranked)["a"] == -float(i)
        assert result.model_version == "fake@1"
        assert 1 <= result.batch_size <= 8
    assert registry.get_sample_value("reflectvlm_vlm_batch_size_sum") == 8
    assert registry.get_sample_value("reflectvlm_vlm_batch_size_count") == len(policy.calls)
    assert registry.get_sample_value("reflectvlm_vlm_queue_depth") == 0


def test_max_batch_size_is_respected() -> None:
    policy = FakePolicy(delay=0.02)

    async def main():
        async with Batcher(lambda: policy, max_batch_size=3, max_wait_ms=20) as batcher:
            await asyncio.gather(*(batcher.submit(Req(i)) for i in range(10)))

    run(main())
    assert sum(policy.calls) == 10 and max(policy.calls) <= 3


def test_zero_wait_still_batches_what_queued_during_a_pass() -> None:
    policy = FakePolicy(delay=0.1)

    async def main():
        async with Batcher(lambda: policy, max_batch_size=16, max_wait_ms=0) as batcher:
            await asyncio.gather(*(batcher.submit(Req(i)) for i in range(6)))

    run(main())
    assert sum(policy.calls) == 6 and len(policy.calls) < 6, policy.calls


def test_full_queue_refuses_at_once_with_retry_after() -> None:
    policy = FakePolicy(delay=0.3)
    registry = CollectorRegistry()

    async def main():
        async with Batcher(lambda: policy, max_batch_size=1, max_wait_ms=0, max_queue=1, registry=registry) as b:
            first = asyncio.create_task(b.submit(Req(1)))
            await asyncio.sleep(0.05)  # the first is running; the queue is empty
            second = asyncio.create_task(b.submit(Req(2)))
            await asyncio.sleep(0.01)  # the second waits in the queue (1 of 1)
            started = time.perf_counter()
            with pytest.raises(QueueFull) as info:
                await b.submit(Req(3))
            assert time.perf_counter() - started < 0.05
            assert info.value.retry_after >= 1 and "queue is full" in str(info.value)
            return await first, await second

    first, second = run(main())
    assert dict(first.ranked)["a"] == -1.0 and dict(second.ranked)["a"] == -2.0
    assert registry.get_sample_value("reflectvlm_vlm_queue_rejected_total") == 1


def test_a_failing_request_fails_alone_and_the_loop_goes_on() -> None:
    policy = FakePolicy(delay=0.02)

    async def main():
        async with Batcher(lambda: policy, max_batch_size=8, max_wait_ms=50) as batcher:
            outcomes = await asyncio.gather(
                *(batcher.submit(Req(i, bad=(i == 2))) for i in range(4)), return_exceptions=True
            )
            after = await batcher.submit(Req(7))
            return outcomes, after

    outcomes, after = run(main())
    assert isinstance(outcomes[2], ValueError) and "bad request" in str(outcomes[2])
    for i in (0, 1, 3):
        assert dict(outcomes[i].ranked)["a"] == -float(i)
    assert dict(after.ranked)["a"] == -7.0


def test_single_failure_is_the_callers_error() -> None:
    policy = FakePolicy()

    async def main():
        async with Batcher(lambda: policy, max_wait_ms=0) as batcher:
            with pytest.raises(ValueError, match="bad request"):
                await batcher.submit(Req(1, bad=True))
            return await batcher.submit(Req(2))

    assert dict(run(main()).ranked)["a"] == -2.0


def test_policy_is_read_per_batch() -> None:
    policies = {"current": FakePolicy("old@1")}

    async def main():
        async with Batcher(lambda: policies["current"], max_wait_ms=0) as batcher:
            before = await batcher.submit(Req(1))
            policies["current"] = FakePolicy("new@2")
            after = await batcher.submit(Req(1))
            return before, after

    before, after = run(main())
    assert (before.model_version, after.model_version) == ("old@1", "new@2")


def test_no_policy_and_not_running() -> None:
    async def main():
        batcher = Batcher(lambda: None, max_wait_ms=0)
        with pytest.raises(BatcherStopped):
            await batcher.submit(Req(1))
        async with batcher:
            with pytest.raises(NoPolicy):
                await batcher.submit(Req(1))

    run(main())


def test_stop_fails_waiting_requests() -> None:
    policy = FakePolicy(delay=0.3)

    async def main():
        batcher = Batcher(lambda: policy, max_batch_size=1, max_wait_ms=0)
        await batcher.start()
        tasks = [asyncio.create_task(batcher.submit(Req(i))) for i in range(3)]
        await asyncio.sleep(0.05)
        await batcher.stop()
        return await asyncio.gather(*tasks, return_exceptions=True)

    outcomes = run(main())
    assert all(isinstance(o, BatcherStopped) for o in outcomes), outcomes


def test_cancelled_caller_does_not_break_the_batch() -> None:
    policy = FakePolicy(delay=0.05)

    async def main():
        async with Batcher(lambda: policy, max_batch_size=4, max_wait_ms=30) as batcher:
            gone = asyncio.create_task(batcher.submit(Req(1)))
            kept = asyncio.create_task(batcher.submit(Req(2)))
            await asyncio.sleep(0)
            gone.cancel()
            return await kept

    assert dict(run(main()).ranked)["a"] == -2.0


def test_bad_limits() -> None:
    with pytest.raises(ValueError, match="max_batch_size"):
        Batcher(lambda: None, max_batch_size=0)
