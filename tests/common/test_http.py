"""The shared HTTP helpers, against a real uvicorn server on loopback."""

from __future__ import annotations

import io
import json
import logging
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from fastapi import FastAPI
from prometheus_client.parser import text_string_to_metric_families

from services.common.actions import parse_action
from services.common.http import (
    ClientError,
    NotReady,
    configure_logging,
    create_app,
    get_request_id,
    run_server,
    validation_detail,
)
from services.common.schemas import StepRequest
from services.common.settings import SimWorkerSettings, load_settings
from tests.helpers import serve_app


class Readiness:
    def __init__(self) -> None:
        self.ready = False
        self.reason: str | None = None

    def __call__(self) -> bool:
        if self.reason:
            raise NotReady(self.reason)
        return self.ready


def build_app(ready: Readiness | None = None, **settings_overrides) -> FastAPI:
    settings = load_settings(SimWorkerSettings, **settings_overrides)
    app = create_app("test-service", "0.0.1", settings, ready_check=ready)
    calls = {"n": 0}

    @app.post("/v1/step")
    def step(req: StepRequest) -> dict:
        action = parse_action(req.action, colors=["red", "blue"])
        return {"action": str(action), "request_id": get_request_id()}

    @app.get("/boom")
    def boom() -> dict:
        calls["n"] += 1
        raise RuntimeError("kaboom")

    @app.get("/aboom")
    async def aboom() -> dict:
        raise KeyError("async kaboom")

    @app.get("/client-error")
    def client_error() -> dict:
        raise ClientError(409, "state token does not fit this task", detail={"expected": "v1"})

    @app.get("/items/{item_id}")
    def item(item_id: int) -> dict:
        return {"item_id": item_id}

    @app.get("/client-error-nan")
    def client_error_nan() -> dict:
        raise ClientError(422, "a value that is not a finite number", detail={"got": [float("nan"), float("-inf")]})

    return app


@pytest.fixture(scope="module")
def ready() -> Readiness:
    return Readiness()


@pytest.fixture(scope="module")
def base_url(ready: Readiness):
    with serve_app(build_app(ready)) as url:
        yield url


@pytest.fixture(scope="module")
def client(base_url: str):
    with httpx.Client(base_url=base_url, timeout=10) as c:
        yield c


def test_healthz(client: httpx.Client) -> None:
    resp = client.get("/healthz")
    assert resp.status_code == 200
    assert resp.json() == {"status": "ok"}


def test_readyz_503_then_200(client: httpx.Client, ready: Readiness) -> None:
    ready.ready = False
    resp = client.get("/readyz")
    assert resp.status_code == 503
    assert resp.json()["status"] == "not ready"
    assert resp.json()["reason"]

    ready.reason = "loading checkpoint"
    resp = client.get("/readyz")
    assert resp.status_code == 503
    assert resp.json() == {"status": "not ready", "reason": "loading checkpoint", "final": False}

    ready.reason = None
    ready.ready = True
    resp = client.get("/readyz")
    assert resp.status_code == 200
    assert resp.json() == {"status": "ready"}


def test_readyz_check_that_crashes_is_not_ready() -> None:
    def check() -> bool:
        raise OSError("disk gone")

    app = create_app("t", "0", None, ready_check=check)
    with serve_app(app) as url:
        resp = httpx.get(f"{url}/readyz")
    assert resp.status_code == 503
    assert "disk gone" in resp.json()["reason"]


def test_no_ready_check_means_ready(live_server) -> None:
    url = live_server(create_app("t", "0"))
    assert httpx.get(f"{url}/readyz").status_code == 200


def test_request_id_echoed(client: httpx.Client) -> None:
    resp = client.get("/healthz", headers={"X-Request-Id": "abc-123"})
    assert resp.headers["x-request-id"] == "abc-123"
    generated = client.get("/healthz").headers["x-request-id"]
    assert len(generated) == 32 and int(generated, 16) >= 0
    # junk ids are replaced, not echoed
    assert (
        client.get("/healthz", headers={"X-Request-Id": "bad id\twith spaces"}).headers["x-request-id"]
        != "bad id\twith spaces"
    )


def test_request_id_visible_in_route(client: httpx.Client) -> None:
    body = {"task": {"seed": 0}, "state": "AAAA", "action": "Pick up Red."}
    resp = client.post("/v1/step", json=body, headers={"X-Request-Id": "rid-7"})
    assert resp.status_code == 200
    assert resp.json() == {"action": "pick up red", "request_id": "rid-7"}


def test_validation_error_names_fields(client: httpx.Client) -> None:
    body = {"task": {"seed": -1, "colour": 3}, "state": "AAAA", "actoin": "done"}
    resp = client.post("/v1/step", json=body)
    assert resp.status_code == 422
    data = resp.json()
    assert data["error"] == "invalid request"
    by_field = {d["field"]: d for d in data["detail"]}
    assert set(by_field) == {"body.task.seed", "body.task.colour", "body.action", "body.actoin"}
    assert by_field["body.task.seed"]["got"] == -1
    assert "greater than or equal to 0" in by_field["body.task.seed"]["message"]
    assert by_field["body.action"]["message"] == "field required"
    assert by_field["body.action"]["got"] is None
    assert "unknown field" in by_field["body.actoin"]["message"]
    assert resp.headers["x-request-id"]


def test_invalid_json_is_422(client: httpx.Client) -> None:
    resp = client.post("/v1/step", content=b"{not json", headers={"content-type": "application/json"})
    assert resp.status_code == 422
    assert resp.json()["error"] == "invalid request"


def test_path_param_validation(client: httpx.Client) -> None:
    resp = client.get("/items/abc")
    assert resp.status_code == 422
    assert resp.json()["detail"][0]["field"] == "path.item_id"
    assert resp.json()["detail"][0]["got"] == "abc"


def test_action_error_is_422_listing_valid(client: httpx.Client) -> None:
    resp = client.post("/v1/step", json={"task": {"seed": 0}, "state": "AAAA", "action": "insert green"})
    assert resp.status_code == 422
    data = resp.json()
    assert "'green'" in data["error"]
    assert data["detail"] == {"got": "green", "valid": ["red", "blue"]}


def test_client_error(client: httpx.Client) -> None:
    resp = client.get("/client-error")
    assert resp.status_code == 409
    assert resp.json() == {"error": "state token does not fit this task", "detail": {"expected": "v1"}}


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_number_in_a_body_is_a_422_that_echoes_it_as_a_string(client: httpx.Client, literal) -> None:
    # JSON has no NaN/Infinity but Python's parser accepts them: the 422 must still serialise
    body = '{"task": {"seed": 0, "failure_rate": LITERAL}, "state": "AAAA", "action": "done"}'
    body = body.replace("LITERAL", literal)
    resp = client.post("/v1/step", content=body, headers={"content-type": "application/json"})
    assert resp.status_code == 422, resp.text
    assert resp.json()["error"] == "invalid request"
    (item,) = resp.json()["detail"]
    assert item["field"] == "body.task.failure_rate" and item["got"] == literal and item["message"], item


def test_client_error_detail_with_non_finite_numbers_is_json(client: httpx.Client) -> None:
    resp = client.get("/client-error-nan")
    assert resp.status_code == 422, resp.text
    assert resp.json()["detail"] == {"got": ["NaN", "-Infinity"]}


def test_validation_detail_is_json_safe() -> None:
    nan, inf = float("nan"), float("inf")
    detail = validation_detail([
        {"type": "finite_number", "loc": ("body", "x"), "msg": "bad", "input": nan},
        {"type": "x", "loc": ("body", "y"), "msg": "bad", "input": {"a": [nan, inf, 1.5], "b": -inf}},
    ])
    json.dumps(detail, allow_nan=False)  # strict JSON
    assert detail[0]["got"] == "NaN"
    assert detail[1]["got"] == {"a": ["NaN", "Infinity", 1.5], "b": "-Infinity"}


def test_client_error_needs_4xx() -> None:
    with pytest.raises(ValueError):
        ClientError(500, "no")


def test_not_found_is_json(client: httpx.Client) -> None:
    resp = client.get("/nope")
    assert resp.status_code == 404
    assert resp.json() == {"error": "Not Found"}
    assert client.delete("/healthz").status_code == 405


@pytest.mark.parametrize("path", ["/boom", "/aboom"])
def test_unexpected_error_is_500_and_server_keeps_serving(
    client: httpx.Client, path: str, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.ERROR, logger="reflectvlm.http"):
        resp = client.get(path, headers={"X-Request-Id": "req-500"})
    assert resp.status_code == 500
    assert resp.json() == {"error": "internal error", "request_id": "req-500"}
    assert resp.headers["x-request-id"] == "req-500"
    assert any(r.exc_info and "kaboom" in str(r.exc_info[1]) for r in caplog.records)
    assert client.get("/healthz").status_code == 200


def test_metrics(client: httpx.Client) -> None:
    client.get("/healthz")
    client.get("/items/5")
    client.get("/items/6")
    client.get("/boom")
    resp = client.get("/metrics")
    assert resp.status_code == 200
    assert resp.headers["content-type"].startswith("text/plain")
    families = {f.name: f for f in text_string_to_metric_families(resp.text)}
    requests = families["reflectvlm_http_requests"]
    counts = {
        (s.labels["route"], s.labels["method"], s.labels["status"]): s.value
        for s in requests.samples
        if s.name == "reflectvlm_http_requests_total"
    }
    assert counts[("/items/{item_id}", "GET", "200")] >= 2  # by route template, not raw path
    assert counts[("/healthz", "GET", "200")] >= 1
    assert counts[("/boom", "GET", "500")] >= 1
    latency = families["reflectvlm_http_request_duration_seconds"]
    routes = {s.labels["route"] for s in latency.samples if s.name.endswith("_count")}
    assert {"/healthz", "/items/{item_id}"} <= routes
    assert "reflectvlm_http_requests_in_flight" in families


def test_metrics_registry_is_per_app() -> None:
    a, b = create_app("a", "0"), create_app("b", "0")
    assert a.state.registry is not b.state.registry


def test_openapi_docs(client: httpx.Client) -> None:
    assert client.get("/docs").status_code == 200
    assert "/v1/step" in client.get("/openapi.json").json()["paths"]


def test_body_size_limit() -> None:
    app = build_app(max_body_bytes=2048)
    with serve_app(app) as url:
        body = {"task": {"seed": 0}, "state": "A" * 4096, "action": "done"}
        resp = httpx.post(f"{url}/v1/step", json=body)
        assert resp.status_code == 413
        assert "at most 2048" in resp.json()["error"]
        assert httpx.post(f"{url}/v1/step", json={**body, "state": "AAAA"}).status_code == 200


def test_bearer_token() -> None:
    app = build_app(auth_token="s3cret")
    body = {"task": {"seed": 0}, "state": "AAAA", "action": "done"}
    with serve_app(app) as url:
        assert httpx.post(f"{url}/v1/step", json=body).status_code == 401
        assert httpx.post(f"{url}/v1/step", json=body, headers={"Authorization": "Bearer nope"}).status_code == 401
        ok = httpx.post(f"{url}/v1/step", json=body, headers={"Authorization": "Bearer s3cret"})
        assert ok.status_code == 200
        for probe in ("/healthz", "/metrics"):
            assert httpx.get(f"{url}{probe}").status_code == 200


def test_concurrent_requests(client: httpx.Client) -> None:
    results: list[int] = []

    def worker() -> None:
        with httpx.Client(base_url=str(client.base_url)) as c:
            for i in range(5):
                results.append(c.get(f"/items/{i}").status_code)

    threads = [threading.Thread(target=worker) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [200] * 20


def test_probes_answer_while_every_thread_of_the_sync_routes_is_busy() -> None:
    """Sync routes share one thread pool (40 threads); the probes must not queue behind them."""
    app = create_app("test-service", "0.0.1", load_settings(SimWorkerSettings, auth_token=None),
                     ready_check=lambda: True)
    release, busy = threading.Event(), []

    @app.get("/block")
    def block() -> dict:
        busy.append(1)
        release.wait(60)
        return {}

    with serve_app(app) as url, ThreadPoolExecutor(48) as pool:
        calls = [pool.submit(httpx.get, f"{url}/block", timeout=90) for _ in range(48)]
        try:
            deadline = time.monotonic() + 30
            while len(busy) < 40 and time.monotonic() < deadline:  # every thread of the pool taken
                time.sleep(0.05)
            timings = {}
            for path in ("/healthz", "/readyz", "/metrics"):
                started = time.perf_counter()
                try:
                    status = httpx.get(f"{url}{path}", timeout=3).status_code
                except httpx.TimeoutException:
                    status = None
                timings[path] = (status, time.perf_counter() - started)
        finally:
            release.set()
        assert [c.result().status_code for c in calls] == [200] * 48
    assert len(busy) == 48
    for path, (status, seconds) in timings.items():
        assert status == 200 and seconds < 0.5, (path, status, seconds)


def test_validation_detail_truncates_big_inputs() -> None:
    detail = validation_detail(
        [{"type": "string_too_long", "loc": ("body", "state"), "msg": "too long", "input": "A" * 10_000}]
    )
    assert detail[0]["field"] == "body.state"
    assert len(detail[0]["got"]) <= 200


def test_json_logging_carries_request_id() -> None:
    stream = io.StringIO()
    handler = configure_logging("info", stream=stream)
    try:
        app = create_app("t", "0")
        log = logging.getLogger("test.route")

        @app.get("/log")
        def log_route() -> dict:
            log.info("inside route", extra={"answer": 42})
            return {}

        with serve_app(app) as url:
            httpx.get(f"{url}/log", headers={"X-Request-Id": "log-1"})
        lines = [json.loads(line) for line in stream.getvalue().splitlines() if line.strip()]
        inside = [r for r in lines if r["message"] == "inside route"]
        assert inside and inside[0]["request_id"] == "log-1" and inside[0]["answer"] == 42
        assert inside[0]["level"] == "info" and inside[0]["logger"] == "test.route"
        access = [r for r in lines if r.get("route") == "/log" and r.get("status") == 200]
        assert access and access[0]["request_id"] == "log-1"
        # calling it again replaces, not duplicates, the handler
        assert configure_logging("warning", stream=stream) is not handler
        assert sum(getattr(h, "_reflectvlm", False) for h in logging.getLogger().handlers) == 1
    finally:
        root = logging.getLogger()
        for h in list(root.handlers):
            if getattr(h, "_reflectvlm", False):
                root.removeHandler(h)
        root.setLevel(logging.WARNING)


def test_run_server_needs_import_string_for_workers() -> None:
    settings = load_settings(SimWorkerSettings, workers=2)
    with pytest.raises(ValueError, match="import string"):
        run_server(create_app("t", "0"), settings)


def test_run_server_serves_from_env_settings(tmp_path) -> None:
    import os
    import subprocess
    import sys

    from tests.helpers import free_port, wait_for_http

    port = free_port()
    code = (
        "from services.common.http import create_app, run_server\n"
        "from services.common.settings import SimWorkerSettings, load_settings\n"
        "settings = load_settings(SimWorkerSettings)\n"
        "run_server(create_app('sub', '0', settings), settings)\n"
    )
    env = {**os.environ, "REFLECTVLM_SIM_PORT": str(port), "REFLECTVLM_SIM_LOG_LEVEL": "info"}
    log_path = tmp_path / "server.log"
    with open(log_path, "w") as log:
        proc = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=log, stdout=log)
    try:
        resp = wait_for_http(f"http://127.0.0.1:{port}/healthz", timeout=30)
        assert resp.json() == {"status": "ok"}
        httpx.get(f"http://127.0.0.1:{port}/healthz", headers={"X-Request-Id": "sub-1"})
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    records = [json.loads(line) for line in log_path.read_text().splitlines() if line.startswith("{")]
    assert any(r.get("request_id") == "sub-1" and r.get("route") == "/healthz" for r in records), log_path.read_text()
    assert all(line.startswith("{") for line in log_path.read_text().splitlines() if line.strip())
