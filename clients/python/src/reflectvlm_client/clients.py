"""Typed clients of the four ReflectVLM services (DESIGN.md section 3): the sim worker,
the VLM server, the dynamics server and the orchestrator API.

Each takes one base URL or a list of replicas and the options of
:class:`~reflectvlm_client.transport.JsonClient` (``timeout``, ``retries``, ``backoff``,
``token``, ...); each call returns the pydantic model of the answer, or raises
:class:`~reflectvlm_client.transport.ServiceError` (``status`` 422 with the server's
reasons in ``detail`` for a request it refuses).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any, TypeVar
from urllib.parse import quote

from pydantic import BaseModel

from .schemas import (
    ChatCompletionRequest,
    ChatCompletionResponse,
    DaggerEvaluationStarted,
    DaggerRun,
    DaggerRunStarted,
    DescribeResponse,
    EpisodeCreated,
    EpisodeRecord,
    EpisodeRequest,
    EvaluationCreated,
    EvaluationRecord,
    EvaluationRequest,
    ExpertResponse,
    HealthResponse,
    ImagineRequest,
    ImagineResponse,
    ModelList,
    PerceiveRequest,
    PerceiveResponse,
    PolicyResponse,
    ProposeRequest,
    ReadinessResponse,
    ReflectRequest,
    ReloadResponse,
    ResetResponse,
    RolloutResponse,
    StepResponse,
    TaskSpec,
)
from .transport import Closing, JsonClient, ServiceError

FINISHED = frozenset({"completed", "failed", "interrupted"})  # an episode's or evaluation's final statuses
Record = TypeVar("Record", EpisodeRecord, EvaluationRecord)


def _body(request: BaseModel | Mapping[str, Any]) -> dict[str, Any]:
    """A request as JSON: a model without its unset optional fields, a mapping as given."""
    if isinstance(request, BaseModel):
        return request.model_dump(mode="json", exclude_none=True)
    return dict(request)


def _task(task: TaskSpec | Mapping[str, Any]) -> dict[str, Any]:
    return task.model_dump() if isinstance(task, BaseModel) else dict(task)


def _size(image_size: int | Sequence[int] | None) -> int | list[int] | None:
    if image_size is None or isinstance(image_size, int):
        return image_size
    return list(image_size)


def _segment(ident: str) -> str:
    return quote(str(ident), safe="")


class ServiceClient(Closing):
    """What every service answers: ``/healthz`` and ``/readyz``. Subclasses name their
    ``service`` (the label of :class:`~reflectvlm_client.transport.CallObserver`)."""

    service = "service"

    def __init__(self, base_urls: str | Sequence[str], **options: Any):
        options.setdefault("service", self.service)
        self.http = JsonClient(base_urls, **options)

    def health(self) -> HealthResponse:
        """``GET /healthz``: the process is alive."""
        return self.http.get("/healthz", HealthResponse)

    def ready(self) -> ReadinessResponse:
        """``GET /readyz``: ``status`` ``ready``, or ``not ready`` with the ``reason`` (a 503, not an error here)."""
        resp = self.http.request("GET", "/readyz", accept=(503,))
        return ReadinessResponse.model_validate_json(resp.content)

    def wait_ready(self, timeout: float = 60.0, poll: float = 0.2) -> ReadinessResponse:
        """Poll ``/readyz`` until ready; a :class:`ServiceError` when the service says it
        never will be by itself (``final``), or after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while True:
            try:
                answer = self.ready()
            except ServiceError as exc:
                if exc.status is not None or time.monotonic() > deadline:
                    raise
                answer = None
            if answer is not None and answer.status == "ready":
                return answer
            if answer is not None and answer.final:
                raise ServiceError(f"{self.http.base_urls} will not become ready: {answer.reason}", 503,
                                   outcome="unavailable", detail=answer.model_dump())
            if time.monotonic() > deadline:
                why = answer.reason if answer is not None else "no answer"
                raise ServiceError(f"{self.http.base_urls} not ready after {timeout}s: {why}", 503,
                                   outcome="unavailable")
            time.sleep(poll)

    def close(self) -> None:
        self.http.close()


class SimWorkerClient(ServiceClient):
    """The sim worker (DESIGN.md 3.1): a pure function of (task, state, action). Every
    call carries the task and the opaque ``state`` token of the previous answer, so any
    replica serves any call and forking a state is free."""

    service = "sim"

    def reset(self, task: TaskSpec | Mapping[str, Any], init_seed: int,
              image_size: int | Sequence[int] | None = None) -> ResetResponse:
        """``POST /v1/reset``: the board's first state, goal image and observation."""
        body = {"task": _task(task), "init_seed": init_seed, "image_size": _size(image_size)}
        return self.http.post("/v1/reset", body, ResetResponse)

    def step(self, task: TaskSpec | Mapping[str, Any], state: str, action: str,
             image_size: int | Sequence[int] | None = None) -> StepResponse:
        """``POST /v1/step``: one action from ``state`` (``executed: false`` with a reason when refused)."""
        body = {"task": _task(task), "state": state, "action": action, "image_size": _size(image_size)}
        return self.http.post("/v1/step", body, StepResponse)

    def rollout(self, task: TaskSpec | Mapping[str, Any], state: str, actions: Sequence[str],
                image_size: int | Sequence[int] | None = None, return_frames: bool = False) -> RolloutResponse:
        """``POST /v1/rollout``: a plan executed from ``state`` (every frame with ``return_frames``)."""
        body = {"task": _task(task), "state": state, "actions": list(actions), "image_size": _size(image_size),
                "return_frames": return_frames}
        return self.http.post("/v1/rollout", body, RolloutResponse)

    def expert(self, task: TaskSpec | Mapping[str, Any], state: str) -> ExpertResponse:
        """``POST /v1/expert``: the privileged oracle's action and the piece statuses."""
        return self.http.post("/v1/expert", {"task": _task(task), "state": state}, ExpertResponse)

    def describe(self, task: TaskSpec | Mapping[str, Any]) -> DescribeResponse:
        """``POST /v1/describe``: the board's pieces, colours and dependency edges."""
        return self.http.post("/v1/describe", {"task": _task(task)}, DescribeResponse)


class VLMServerClient(ServiceClient):
    """The VLM server (DESIGN.md 3.2): the policy's proposals and reflections, what its
    vision tower reads, an OpenAI-compatible chat subset, checkpoint reloads."""

    service = "vlm"

    def propose(self, request: ProposeRequest) -> PolicyResponse:
        """``POST /v1/propose``: the next action from the goal and current images."""
        return self.http.post("/v1/propose", _body(request), PolicyResponse)

    def reflect(self, request: ReflectRequest) -> PolicyResponse:
        """``POST /v1/reflect``: the next action, revised after seeing where the plan leads."""
        return self.http.post("/v1/reflect", _body(request), PolicyResponse)

    def perceive(self, request: PerceiveRequest) -> PerceiveResponse:
        """``POST /v1/perceive``: per colour, what the vision tower reads in a frame."""
        return self.http.post("/v1/perceive", _body(request), PerceiveResponse)

    def models(self) -> ModelList:
        """``GET /v1/models``: the model served (its id is the model version)."""
        return self.http.get("/v1/models", ModelList)

    def served_version(self) -> str | None:
        """The version of the model served (``None``: it lists none)."""
        data = self.models().data
        return data[0].id if data else None

    def chat(self, request: ChatCompletionRequest | Mapping[str, Any]) -> ChatCompletionResponse:
        """``POST /v1/chat/completions`` (not streamed: use an OpenAI client for ``stream``)."""
        body = _body(request)
        if body.get("stream"):
            raise ValueError("chat() reads one chat.completion; for stream=true use an OpenAI client "
                             "(base_url=<server>/v1)")
        return self.http.post("/v1/chat/completions", body, ChatCompletionResponse)

    def reload(self, checkpoint: str) -> ReloadResponse:
        """``POST /admin/reload``: serve the checkpoint directory ``checkpoint`` (as the
        server sees it, under its reload roots) without a restart; 409 while another
        reload runs."""
        return self.http.post("/admin/reload", {"checkpoint": str(checkpoint)}, ReloadResponse)


class DynamicsServerClient(ServiceClient):
    """The dynamics server (DESIGN.md 3.3): the diffusion model's imagined next images."""

    service = "dynamics"

    def imagine(self, request: ImagineRequest) -> ImagineResponse:
        """``POST /v1/imagine``: I_t, a_t -> I_{t+1}; with ``actions``, the steps chained."""
        return self.http.post("/v1/imagine", _body(request), ImagineResponse)


class OrchestratorClient(ServiceClient):
    """The orchestrator API (DESIGN.md 3.4): episodes, batch evaluations and DAgger
    runs, each started in the background and polled."""

    service = "orchestrator"

    # --- episodes ---------------------------------------------------------------

    def create_episode(self, request: EpisodeRequest) -> EpisodeCreated:
        """``POST /v1/episodes``: start an episode (a 503 while the replica's queue is full is retried)."""
        return self.http.post("/v1/episodes", _body(request), EpisodeCreated)

    def get_episode(self, episode_id: str) -> EpisodeRecord:
        """``GET /v1/episodes/{id}``: the record as stored after its latest step."""
        return self.http.get(f"/v1/episodes/{_segment(episode_id)}", EpisodeRecord, route="/v1/episodes/{id}")

    def wait_episode(self, episode_id: str, timeout: float = 600.0, poll: float = 0.2) -> EpisodeRecord:
        """Poll the episode until it ends (completed, failed or interrupted)."""
        return self._wait(lambda: self.get_episode(episode_id), f"episode {episode_id}", timeout, poll)

    def episode_filmstrip(self, episode_id: str) -> bytes:
        """``GET /v1/episodes/{id}/filmstrip.png``: the episode drawn as a filmstrip (PNG bytes)."""
        return self.http.request("GET", f"/v1/episodes/{_segment(episode_id)}/filmstrip.png",
                                 route="/v1/episodes/{id}/filmstrip.png").content

    def episode_video(self, episode_id: str, fps: float | None = None) -> bytes:
        """``GET /v1/episodes/{id}/video.mp4``: the episode as an H.264 MP4, ``fps`` steps a second."""
        params = {"fps": fps} if fps is not None else None
        return self.http.request("GET", f"/v1/episodes/{_segment(episode_id)}/video.mp4", params=params,
                                 route="/v1/episodes/{id}/video.mp4").content

    # --- evaluations ------------------------------------------------------------

    def create_evaluation(self, request: EvaluationRequest) -> EvaluationCreated:
        """``POST /v1/evaluations``: start a batch evaluation into a run directory of the orchestrator's."""
        return self.http.post("/v1/evaluations", _body(request), EvaluationCreated)

    def get_evaluation(self, evaluation_id: str) -> EvaluationRecord:
        """``GET /v1/evaluations/{id}``: its status and, once it ended, its summary."""
        return self.http.get(f"/v1/evaluations/{_segment(evaluation_id)}", EvaluationRecord,
                             route="/v1/evaluations/{id}")

    def wait_evaluation(self, evaluation_id: str, timeout: float = 3600.0, poll: float = 1.0) -> EvaluationRecord:
        """Poll the evaluation until it ends (completed, failed or interrupted)."""
        return self._wait(lambda: self.get_evaluation(evaluation_id), f"evaluation {evaluation_id}", timeout, poll)

    def resume_evaluation(self, evaluation_id: str) -> EvaluationCreated:
        """``POST /v1/evaluations/{id}/resume``: run what an interrupted or failed evaluation has not finished."""
        return self.http.post(f"/v1/evaluations/{_segment(evaluation_id)}/resume", None, EvaluationCreated,
                              route="/v1/evaluations/{id}/resume")

    # --- DAgger runs ------------------------------------------------------------

    def create_dagger_run(self, name: str, **options: Any) -> DaggerRunStarted:
        """``POST /v1/dagger/runs``: start (or, with the same options, resume) the run
        ``name``; ``options`` are ``reflectvlm dagger``'s in snake case (``iterations=2,
        trajectories=10, sim_urls=[...]``, ...; the orchestrator's OpenAPI at ``/docs``
        lists them and refuses an unknown one)."""
        return self.http.post("/v1/dagger/runs", {"name": name, **options}, DaggerRunStarted)

    def get_dagger_run(self, run_id: str) -> DaggerRun:
        """``GET /v1/dagger/runs/{id}``: the run's status, iterations and table."""
        return self.http.get(f"/v1/dagger/runs/{_segment(run_id)}", DaggerRun, route="/v1/dagger/runs/{id}")

    def add_dagger_evaluation(self, run_id: str, iterations: Sequence[int] | None = None,
                              **options: Any) -> DaggerEvaluationStarted:
        """``POST /v1/dagger/runs/{id}/evaluations``: evaluate finished iterations of a
        stopped run again (``reflectvlm dagger-eval``'s options: ``modes``, ``tasks``,
        ``seeds``, ...); the default iteration is the run's last."""
        body = {**options, **({"iterations": list(iterations)} if iterations is not None else {})}
        return self.http.post(f"/v1/dagger/runs/{_segment(run_id)}/evaluations", body, DaggerEvaluationStarted,
                              route="/v1/dagger/runs/{id}/evaluations")

    @staticmethod
    def _wait(read: Callable[[], Record], what: str, timeout: float, poll: float) -> Record:
        deadline = time.monotonic() + timeout
        while True:
            record = read()
            if record.status in FINISHED:
                return record
            if time.monotonic() > deadline:
                raise TimeoutError(f"{what} is still {record.status} after {timeout}s")
            time.sleep(poll)


__all__ = ["FINISHED", "DynamicsServerClient", "OrchestratorClient", "ServiceClient", "SimWorkerClient",
           "VLMServerClient"]
