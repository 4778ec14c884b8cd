"""One small Protocol per role, met by an HTTP client and by the in-process
implementation, so planners and tests do not care which they hold."""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Sequence
from typing import Protocol, TypeVar

import httpx
from prometheus_client import CollectorRegistry, Counter, Histogram
from pydantic import BaseModel

from services.common.http import REQUEST_ID_HEADER, get_request_id
from services.common.schemas import (
    DescribeResponse,
    ExpertResponse,
    PerceiveRequest,
    PerceiveResponse,
    PolicyResponse,
    ProposeRequest,
    ReflectRequest,
    ResetResponse,
    RolloutResponse,
    StepResponse,
    TaskSpec,
)

R = TypeVar("R", bound=BaseModel)


class SimClient(Protocol):
    def reset(self, task: TaskSpec, init_seed: int, image_size: tuple[int, int] | None = None) -> ResetResponse: ...

    def step(
        self, task: TaskSpec, state: str, action: str, image_size: tuple[int, int] | None = None
    ) -> StepResponse: ...

    def rollout(
        self,
        task: TaskSpec,
        state: str,
        actions: list[str],
        image_size: tuple[int, int] | None = None,
        return_frames: bool = False,
    ) -> RolloutResponse: ...

    def expert(self, task: TaskSpec, state: str) -> ExpertResponse: ...

    def describe(self, task: TaskSpec) -> DescribeResponse: ...


class PolicyClient(Protocol):
    """The VLM role (vlm_server, DESIGN.md 3.2). Met by :class:`HttpPolicyClient`
    and by ``services.vlm_server.service.LocalPolicy`` (a checkpoint in process)."""

    def propose(self, request: ProposeRequest) -> PolicyResponse: ...

    def reflect(self, request: ReflectRequest) -> PolicyResponse: ...


class PerceptionClient(Protocol):
    """What the VLM's vision tower reads in a frame (``/v1/perceive``). Met by
    :class:`HttpPolicyClient` and by ``LocalPolicy`` of a checkpoint whose tower reads
    concepts."""

    def perceive(self, request: PerceiveRequest) -> PerceiveResponse: ...


class ServiceError(RuntimeError):
    """A service answered with an error, or could not be reached after retries."""

    def __init__(self, message: str, status: int | None = None, outcome: str = "refused"):
        super().__init__(message)
        self.status = status
        self.outcome = outcome  # the CallMetrics label


def bearer_headers(token: str | None) -> dict[str, str]:
    """The ``Authorization`` header a token-protected service wants (none without a token)."""
    return {"Authorization": f"Bearer {token}"} if token else {}


class CallMetrics:
    """What a process's calls to the services cost, on its ``/metrics``: seconds per
    call (retries and backoff included) by service, path and outcome (``ok``,
    ``refused``: a 4xx/5xx answer, ``timeout``, ``unavailable``: gave up after retries),
    and the retries themselves."""

    BUCKETS = (0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)

    def __init__(self, registry: CollectorRegistry) -> None:
        self.seconds = Histogram("reflectvlm_orch_service_call_seconds",
                                 "seconds per call to a service, retries included, by service, path and outcome",
                                 ["service", "path", "outcome"], buckets=self.BUCKETS, registry=registry)
        self.retries = Counter("reflectvlm_orch_service_call_retries",
                               "calls to a service sent again after a connection error or a 503",
                               ["service", "path"], registry=registry)


class HttpJsonClient:
    """POSTs JSON to one of several replicas (round robin), retrying connection
    errors and 503s with exponential backoff on the next replica. ``service`` names
    the role in ``metrics`` (a :class:`CallMetrics`, optional)."""

    def __init__(
        self,
        base_urls: str | Sequence[str],
        timeout: float = 60.0,
        retries: int = 4,
        backoff: float = 0.2,
        token: str | None = None,
        service: str = "service",
        metrics: CallMetrics | None = None,
    ):
        urls = [base_urls] if isinstance(base_urls, str) else list(base_urls)
        if not urls:
            raise ValueError("expected at least one service URL, got none")
        self.base_urls = [u.rstrip("/") for u in urls]
        self.retries = retries
        self.backoff = backoff
        self._http = httpx.Client(timeout=timeout, headers=bearer_headers(token))
        self._next = itertools.cycle(range(len(self.base_urls)))
        self._lock = threading.Lock()
        self.service = service
        self.metrics = metrics

    def _pick(self) -> str:
        with self._lock:
            return self.base_urls[next(self._next)]

    def post(self, path: str, body: dict, response_model: type[R]) -> R:
        if self.metrics is None:
            return self._post(path, body, response_model)
        started = time.perf_counter()
        outcome = "ok"
        try:
            return self._post(path, body, response_model)
        except ServiceError as exc:
            outcome = exc.outcome
            raise
        finally:
            self.metrics.seconds.labels(self.service, path, outcome).observe(time.perf_counter() - started)

    def _post(self, path: str, body: dict, response_model: type[R]) -> R:
        last_error = "no attempt"
        headers = {}
        request_id = get_request_id()
        if request_id:
            headers[REQUEST_ID_HEADER] = request_id
        for attempt in range(self.retries + 1):
            url = self._pick() + path
            try:
                resp = self._http.post(url, json=body, headers=headers)
            except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as exc:
                last_error = f"{url}: {type(exc).__name__}: {exc}"
            except httpx.TimeoutException as exc:
                raise ServiceError(f"{url} timed out: {exc}", outcome="timeout") from exc
            else:
                if resp.status_code == 503:
                    last_error = f"{url}: 503 {resp.text[:200]}"
                elif resp.status_code >= 400:
                    raise ServiceError(f"{url} answered {resp.status_code}: {resp.text[:500]}", resp.status_code)
                else:
                    return response_model.model_validate_json(resp.content)
            if attempt < self.retries:
                if self.metrics is not None:
                    self.metrics.retries.labels(self.service, path).inc()
                time.sleep(self.backoff * 2**attempt)
        raise ServiceError(f"gave up after {self.retries + 1} attempts: {last_error}", outcome="unavailable")

    def close(self) -> None:
        self._http.close()


class HttpSimClient:
    """The simulator role over HTTP (sim_worker, DESIGN.md 3.1)."""

    def __init__(self, base_urls: str | Sequence[str], **kwargs):
        self._client = HttpJsonClient(base_urls, **{"service": "sim", **kwargs})

    @staticmethod
    def _size(image_size):
        return list(image_size) if image_size else None

    def reset(self, task, init_seed, image_size=None) -> ResetResponse:
        body = {"task": task.model_dump(), "init_seed": init_seed, "image_size": self._size(image_size)}
        return self._client.post("/v1/reset", body, ResetResponse)

    def step(self, task, state, action, image_size=None) -> StepResponse:
        body = {"task": task.model_dump(), "state": state, "action": action, "image_size": self._size(image_size)}
        return self._client.post("/v1/step", body, StepResponse)

    def rollout(self, task, state, actions, image_size=None, return_frames=False) -> RolloutResponse:
        body = {
            "task": task.model_dump(),
            "state": state,
            "actions": list(actions),
            "image_size": self._size(image_size),
            "return_frames": return_frames,
        }
        return self._client.post("/v1/rollout", body, RolloutResponse)

    def expert(self, task, state) -> ExpertResponse:
        return self._client.post("/v1/expert", {"task": task.model_dump(), "state": state}, ExpertResponse)

    def describe(self, task) -> DescribeResponse:
        return self._client.post("/v1/describe", {"task": task.model_dump()}, DescribeResponse)

    def close(self) -> None:
        self._client.close()


class HttpPolicyClient:
    """The VLM role over HTTP."""

    def __init__(self, base_urls: str | Sequence[str], **kwargs):
        self._client = HttpJsonClient(base_urls, **{"service": "vlm", **kwargs})

    def propose(self, request: ProposeRequest) -> PolicyResponse:
        return self._client.post("/v1/propose", request.model_dump(exclude_none=True), PolicyResponse)

    def reflect(self, request: ReflectRequest) -> PolicyResponse:
        return self._client.post("/v1/reflect", request.model_dump(exclude_none=True), PolicyResponse)

    def perceive(self, request: PerceiveRequest) -> PerceiveResponse:
        return self._client.post("/v1/perceive", request.model_dump(exclude_none=True), PerceiveResponse)

    def close(self) -> None:
        self._client.close()


# --- the dynamics role ------------------------------------------------------

from services.common.schemas import ImagineRequest, ImagineResponse  # noqa: E402


class DynamicsClient(Protocol):
    """The diffusion dynamics role (dynamics_server, DESIGN.md 3.3). Met by
    :class:`HttpDynamicsClient` and by ``services.dynamics_server.service.LocalDynamics``."""

    def imagine(self, request: ImagineRequest) -> ImagineResponse: ...


class HttpDynamicsClient:
    """The dynamics role over HTTP."""

    def __init__(self, base_urls: str | Sequence[str], **kwargs):
        self._client = HttpJsonClient(base_urls, **{"service": "dynamics", **kwargs})

    def imagine(self, request: ImagineRequest) -> ImagineResponse:
        return self._client.post("/v1/imagine", request.model_dump(exclude_none=True), ImagineResponse)

    def close(self) -> None:
        self._client.close()


# --- the VLM server's administration (DAgger serves each new checkpoint) ------

from pathlib import Path  # noqa: E402


def served_version(vlm_url: str, timeout: float = 10.0, token: str | None = None) -> str | None:
    """The model version the VLM server at ``vlm_url`` serves (``GET /v1/models``; None: it lists none)."""
    resp = httpx.get(f"{vlm_url.rstrip('/')}/v1/models", timeout=timeout, headers=bearer_headers(token))
    resp.raise_for_status()
    data = resp.json().get("data") or []
    return data[0]["id"] if data else None


def reload_vlm(vlm_url: str, checkpoint: Path | str, expected_version: str | None = None, timeout: float = 600.0,
               attempts: int = 5, token: str | None = None) -> dict:
    """Make the VLM server at ``vlm_url`` serve ``checkpoint`` (a directory it sees;
    ``POST /admin/reload``, with ``token`` as the bearer token when given), unless it
    already does; returns ``{model_version, previous_version, reloaded}``. A
    ServiceError says why it could not."""
    url = vlm_url.rstrip("/")
    try:
        current = served_version(url, token=token)
    except httpx.HTTPStatusError as exc:
        status = exc.response.status_code
        if status == 401:
            raise ServiceError(f"the VLM server at {url} refused the bearer token (401): set "
                               "REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN to its REFLECTVLM_VLM_AUTH_TOKEN", status) from exc
        raise ServiceError(f"the VLM server at {url} answered GET /v1/models with {status}: "
                           f"{exc.response.text[:300]}", status) from exc
    except httpx.HTTPError as exc:
        raise ServiceError(f"the VLM server at {url} does not answer GET /v1/models ({exc}); start it "
                           "(reflectvlm serve vlm-server) or drop --vlm-url", outcome="unavailable") from exc
    if expected_version and current == expected_version:
        return {"model_version": current, "previous_version": current, "reloaded": False}
    last = ""
    for attempt in range(attempts):
        try:
            resp = httpx.post(f"{url}/admin/reload", json={"checkpoint": str(checkpoint)}, timeout=timeout,
                              headers=bearer_headers(token))
        except httpx.HTTPError as exc:
            last = f"{type(exc).__name__}: {exc}"
        else:
            if resp.status_code == 200:
                body = resp.json()
                if expected_version and body["model_version"] != expected_version:
                    raise ServiceError(f"the VLM server at {url} loaded {checkpoint} as {body['model_version']!r}, "
                                       f"expected {expected_version!r}: does it see the same files?")
                return {**body, "reloaded": True}
            if resp.status_code != 409:  # 409: another reload is running
                raise ServiceError(f"the VLM server at {url} refused to load {checkpoint}: {resp.status_code} "
                                   f"{resp.text[:300]}", resp.status_code)
            last = "409 another reload is in progress"
        time.sleep(min(10.0, 0.5 * 2**attempt))
    raise ServiceError(f"could not reload the VLM server at {url} with {checkpoint}: {last}", outcome="unavailable")
