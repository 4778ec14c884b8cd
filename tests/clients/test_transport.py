"""The client package's transport (``reflectvlm_client.JsonClient``) against a real sim
worker under uvicorn on loopback: a server that fails and then answers is retried
(``Retry-After`` honoured), a dead replica is skipped, calls go round robin, the bearer
token is sent, and a 4xx is a :class:`ServiceError` with its status and the server's
reasons, not retried."""

from __future__ import annotations

import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
from reflectvlm_client import ServiceError, SimWorkerClient, TaskSpec  # noqa: E402

from services.common.settings import SimWorkerSettings  # noqa: E402
from services.sim_worker.app import create_sim_app  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402
from tests.helpers import free_port  # noqa: E402

TASK = TaskSpec(seed=3)
DESCRIBE = "/v1/describe"


class Flaky:
    """An ASGI app in front of ``app``: the first ``failures`` HTTP requests are answered
    503 with ``Retry-After``, the rest pass through; every request's headers are kept."""

    def __init__(self, app, failures: int = 0, retry_after: str = "0") -> None:
        self.app = app
        self.failures = failures
        self.retry_after = retry_after
        self.seen: list[dict[str, str]] = []

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] == "http" and scope["path"] != "/readyz":
            self.seen.append({k.decode(): v.decode() for k, v in scope["headers"]})
            if self.failures > 0:
                self.failures -= 1
                await send({"type": "http.response.start", "status": 503,
                            "headers": [(b"content-type", b"application/json"),
                                        (b"retry-after", self.retry_after.encode())]})
                await send({"type": "http.response.body", "body": b'{"error": "warming up"}'})
                return
        await self.app(scope, receive, send)


class Observer:
    """A :class:`reflectvlm_client.CallObserver` that keeps what it is told."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, str, str]] = []
        self.retries: list[tuple[str, str]] = []

    def observe(self, service: str, path: str, outcome: str, seconds: float) -> None:
        self.calls.append((service, path, outcome))

    def retried(self, service: str, path: str) -> None:
        self.retries.append((service, path))


def sim_app(**settings):
    """A sim worker with a simulator of its own (the app closes it when it stops)."""
    return create_sim_app(SimWorkerSettings(port=0, **settings), simulator=Simulator(cache_size=1))


def test_a_server_that_fails_then_answers_is_retried(live_server) -> None:
    flaky = Flaky(sim_app(), failures=2)
    observer = Observer()
    with SimWorkerClient(live_server(flaky), retries=2, backoff=0.0, metrics=observer) as sim:
        described = sim.describe(TASK)
    assert described.seed == 3 and described.colors
    assert len(flaky.seen) == 3
    assert observer.retries == [("sim", DESCRIBE)] * 2 and observer.calls == [("sim", DESCRIBE, "ok")]


def test_retry_after_is_honoured_and_a_server_that_keeps_failing_is_given_up(live_server) -> None:
    flaky = Flaky(sim_app(), failures=1, retry_after="1")
    with SimWorkerClient(live_server(flaky), retries=1, backoff=0.0) as sim:
        started = time.monotonic()
        assert sim.describe(TASK).seed == 3
        assert time.monotonic() - started >= 0.9  # the answer's Retry-After, not the zero backoff
        flaky.failures, flaky.retry_after = 5, "0"
        with pytest.raises(ServiceError, match="gave up after 2 attempts") as gave_up:
            sim.describe(TASK)
    assert gave_up.value.status == 503 and gave_up.value.outcome == "unavailable"


def test_calls_go_round_robin_and_a_dead_replica_is_skipped(live_server) -> None:
    first, second = Flaky(sim_app()), Flaky(sim_app())
    urls = [live_server(first), live_server(second)]
    with SimWorkerClient(urls, retries=0) as sim:
        for _ in range(4):
            sim.describe(TASK)
    assert len(first.seen) == len(second.seen) == 2
    observer = Observer()
    with SimWorkerClient([f"http://127.0.0.1:{free_port()}", urls[0]], retries=1, backoff=0.0,
                         metrics=observer) as sim:
        assert sim.describe(TASK).seed == 3
    assert observer.retries == [("sim", DESCRIBE)] and observer.calls == [("sim", DESCRIBE, "ok")]
    with SimWorkerClient(f"http://127.0.0.1:{free_port()}", retries=1, backoff=0.0) as dead:
        with pytest.raises(ServiceError, match="gave up after 2 attempts.*ConnectError") as unreachable:
            dead.describe(TASK)
    assert unreachable.value.status is None and unreachable.value.outcome == "unavailable"


def test_the_bearer_token_is_sent(live_server) -> None:
    guarded = Flaky(sim_app(auth_token="s3cret"))
    url = live_server(guarded)
    with SimWorkerClient(url, retries=3, backoff=0.0) as anonymous:
        with pytest.raises(ServiceError, match="401") as refused:
            anonymous.describe(TASK)
        assert anonymous.health().status == "ok"  # the probes need no token
    assert refused.value.status == 401 and refused.value.outcome == "refused"
    assert len(guarded.seen) == 2 and "authorization" not in guarded.seen[0]  # a 401 is not retried
    with SimWorkerClient(url, token="s3cret") as sim:
        assert sim.describe(TASK).seed == 3
    assert guarded.seen[-1]["authorization"] == "Bearer s3cret"


def test_a_4xx_is_a_service_error_with_the_status_and_the_reasons(live_server) -> None:
    flaky = Flaky(sim_app())
    with SimWorkerClient(live_server(flaky), retries=3) as sim:
        first = sim.reset(TASK, 0, 32)
        with pytest.raises(ServiceError, match="422") as refused:
            sim.step(TASK, first.state, "fly red")
    assert refused.value.status == 422 and refused.value.outcome == "refused"
    assert "pick up <color>" in refused.value.detail["error"], refused.value.detail  # what is valid
    assert len(flaky.seen) == 2  # reset, then the refused step once
