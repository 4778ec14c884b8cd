"""One small Protocol per role, met by an HTTP client and by the in-process
implementation, so planners and tests do not care which they hold.

The HTTP clients are the client package's (``reflectvlm_client``, ``clients/python``:
retries, backoff, round robin, the bearer token, :class:`ServiceError`); here they also
carry the request id of the call being served (``X-Request-Id``) and report to this
process's :class:`CallMetrics`."""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol

from prometheus_client import CollectorRegistry, Counter, Histogram
from reflectvlm_client import DynamicsServerClient, JsonClient, SimWorkerClient, VLMServerClient
from reflectvlm_client.transport import ServiceError, bearer_headers

from services.common.http import REQUEST_ID_HEADER, get_request_id
from services.common.schemas import (
    DescribeResponse,
    ExpertResponse,
    ImagineRequest,
    ImagineResponse,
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


class CallMetrics:
    """What a process's calls to the services cost, on its ``/metrics``: seconds per
    call (retries and backoff included) by service, path and outcome (``ok``,
    ``refused``: a 4xx/5xx answer, ``timeout``, ``unavailable``: gave up after retries),
    and the retries themselves. A :class:`reflectvlm_client.CallObserver`."""

    BUCKETS = (0.002, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)

    def __init__(self, registry: CollectorRegistry) -> None:
        self.seconds = Histogram("reflectvlm_orch_service_call_seconds",
                                 "seconds per call to a service, retries included, by service, path and outcome",
                                 ["service", "path", "outcome"], buckets=self.BUCKETS, registry=registry)
        self.retries = Counter("reflectvlm_orch_service_call_retries",
                               "calls to a service sent again after a connection error or a 503",
                               ["service", "path"], registry=registry)

    def observe(self, service: str, path: str, outcome: str, seconds: float) -> None:
        self.seconds.labels(service, path, outcome).observe(seconds)

    def retried(self, service: str, path: str) -> None:
        self.retries.labels(service, path).inc()


def request_id_headers() -> Mapping[str, str]:
    """The id of the request this process is serving, for the services' logs (none outside one)."""
    request_id = get_request_id()
    return {REQUEST_ID_HEADER: request_id} if request_id else {}


class _InProject:
    """A client of the package that sends the request id of the call being served."""

    def __init__(self, base_urls: str | Sequence[str], **kwargs: Any):
        super().__init__(base_urls, **{"headers": request_id_headers, **kwargs})


class HttpJsonClient(_InProject, JsonClient):
    """JSON to one of several replicas (:class:`reflectvlm_client.JsonClient`): round
    robin, connection errors and 503s retried with backoff on the next replica."""


class HttpSimClient(_InProject, SimWorkerClient):
    """The simulator role over HTTP (sim_worker, DESIGN.md 3.1)."""


class HttpPolicyClient(_InProject, VLMServerClient):
    """The VLM role (and the perception one) over HTTP."""


# --- the dynamics role ------------------------------------------------------


class DynamicsClient(Protocol):
    """The diffusion dynamics role (dynamics_server, DESIGN.md 3.3). Met by
    :class:`HttpDynamicsClient` and by ``services.dynamics_server.service.LocalDynamics``."""

    def imagine(self, request: ImagineRequest) -> ImagineResponse: ...


class HttpDynamicsClient(_InProject, DynamicsServerClient):
    """The dynamics role over HTTP."""


# --- the VLM server's administration (DAgger serves each new checkpoint) ------


def served_version(vlm_url: str, timeout: float = 10.0, token: str | None = None) -> str | None:
    """The model version the VLM server at ``vlm_url`` serves (``GET /v1/models``; None: it lists none).
    A :class:`ServiceError` when it does not answer, or refuses."""
    with HttpPolicyClient(vlm_url, timeout=timeout, retries=0, token=token) as client:
        return client.served_version()


def reload_vlm(vlm_url: str, checkpoint: Path | str, expected_version: str | None = None, timeout: float = 600.0,
               attempts: int = 5, token: str | None = None) -> dict:
    """Make the VLM server at ``vlm_url`` serve ``checkpoint`` (a directory it sees;
    ``POST /admin/reload``, with ``token`` as the bearer token when given), unless it
    already does; returns ``{model_version, previous_version, reloaded}``. A
    ServiceError says why it could not."""
    url = vlm_url.rstrip("/")
    try:
        current = served_version(url, token=token)
    except ServiceError as exc:
        status = exc.status
        if status == 401:
            raise ServiceError(f"the VLM server at {url} refused the bearer token (401): set "
                               "REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN to its REFLECTVLM_VLM_AUTH_TOKEN", status) from exc
        if status is not None:
            raise ServiceError(f"the VLM server at {url} answered GET /v1/models with {status}: {exc}", status) from exc
        raise ServiceError(f"the VLM server at {url} does not answer GET /v1/models ({exc}); start it "
                           "(reflectvlm serve vlm-server) or drop --vlm-url", outcome="unavailable") from exc
    if expected_version and current == expected_version:
        return {"model_version": current, "previous_version": current, "reloaded": False}
    last = ""
    with HttpPolicyClient(url, timeout=timeout, retries=0, token=token) as client:
        for attempt in range(attempts):
            try:
                answer = client.reload(str(checkpoint))
            except ServiceError as exc:
                if exc.status is not None and exc.status != 409:  # 409: another reload is running
                    raise ServiceError(f"the VLM server at {url} refused to load {checkpoint}: {exc}",
                                       exc.status) from exc
                last = "409 another reload is in progress" if exc.status == 409 else str(exc)
            else:
                if expected_version and answer.model_version != expected_version:
                    raise ServiceError(f"the VLM server at {url} loaded {checkpoint} as {answer.model_version!r}, "
                                       f"expected {expected_version!r}: does it see the same files?")
                return {**answer.model_dump(), "reloaded": True}
            time.sleep(min(10.0, 0.5 * 2**attempt))
    raise ServiceError(f"could not reload the VLM server at {url} with {checkpoint}: {last}", outcome="unavailable")


__all__ = [
    "CallMetrics",
    "DynamicsClient",
    "HttpDynamicsClient",
    "HttpJsonClient",
    "HttpPolicyClient",
    "HttpSimClient",
    "PerceptionClient",
    "PolicyClient",
    "ServiceError",
    "SimClient",
    "bearer_headers",
    "reload_vlm",
    "request_id_headers",
    "served_version",
]
