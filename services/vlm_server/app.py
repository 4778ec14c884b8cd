"""HTTP routes of the vlm_server (DESIGN.md section 3.2). Routes translate wire
models and call :mod:`.service` and the :class:`~.batching.Batcher`; nothing more.

* ``POST /v1/propose``, ``POST /v1/reflect``: constrained decoding over every legal
  action; concurrent calls share one forward pass (bounded wait, bounded queue; a
  full queue is a 503 with ``Retry-After``).
* ``POST /v1/chat/completions``, ``GET /v1/models``: an OpenAI-compatible subset.
* ``POST /admin/reload``: load another checkpoint and swap it in; on failure the old
  one keeps serving.

The checkpoint loads in the background after start-up, so ``/healthz`` answers at
once and ``/readyz`` is 503 (with the reason) until the model is loaded and warmed up.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import Counter, Gauge

from services.common.http import ClientError, NotReady, create_app
from services.common.schemas import (
    ChatChoice,
    ChatCompletionRequest,
    ChatCompletionResponse,
    ChatResponseMessage,
    ChatUsage,
    ErrorResponse,
    ModelCard,
    ModelList,
    PolicyResponse,
    ProposeRequest,
    ReflectRequest,
    ReloadRequest,
    ReloadResponse,
)
from services.common.settings import VLMServerSettings, load_settings

from .batching import Batcher, BatcherError, QueueFull
from .model import ModelLoadError, VLMPolicy
from .service import (
    ChatInputError,
    PolicySlot,
    chat_inputs,
    count_tokens,
    load_policy,
    policy_response,
    propose_score_request,
    reflect_score_request,
    warm_up_request,
)

VERSION = "0.1.0"
OWNER = "reflectvlm"
logger = logging.getLogger("reflectvlm.vlm")

_UNAVAILABLE = {503: {"model": ErrorResponse, "description": "queue full or no model loaded (see Retry-After)"}}
_INVALID = {422: {"model": ErrorResponse, "description": "invalid request: the message says what was expected"}}


class Unavailable(Exception):
    """Answered 503 with ``Retry-After``: the server cannot serve this now."""

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after


def create_vlm_app(settings: VLMServerSettings | None = None, policy: VLMPolicy | None = None) -> FastAPI:
    """The vlm_server app. ``policy`` serves as given (no checkpoint is loaded);
    otherwise ``settings.checkpoint`` loads at start-up."""
    settings = settings or load_settings(VLMServerSettings)
    slot = PolicySlot(policy)
    checkpoint_path = settings.checkpoint_path()
    startup: list[asyncio.Task] = []

    async def initial_load() -> None:
        try:
            if slot.current is None:
                loaded = await asyncio.to_thread(load_policy, checkpoint_path, True, settings.device, settings.dtype)
                if slot.current is None:  # unless a reload won the race
                    swapped(loaded, None)
            else:
                await asyncio.to_thread(slot.current.score, [warm_up_request()])
                swapped(slot.current, None)
            slot.warmed = True
            logger.info("serving %s", slot.current.model_version)
        except ModelLoadError as exc:
            slot.error = str(exc)
            logger.error("cannot load the VLM checkpoint: %s", exc)
        except Exception as exc:  # stay up and say why on /readyz
            slot.error = f"warm-up failed: {type(exc).__name__}: {exc}"
            logger.exception("VLM warm-up failed")

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        import torch

        torch.set_num_threads(settings.torch_threads)
        torch.set_flush_denormal(True)  # denormal activations made elementwise ops ~3x slower on CPU
        await batcher.start()
        startup.append(asyncio.create_task(initial_load(), name="vlm-initial-load"))
        try:
            yield
        finally:
            for task in startup:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await batcher.stop()

    def ready() -> bool:
        if slot.current is None:
            if slot.error:
                raise NotReady(f"no checkpoint loaded: {slot.error}")
            raise NotReady(f"loading checkpoint {checkpoint_path}")
        if not slot.warmed:
            raise NotReady(f"warming up {slot.current.model_version}")
        return True

    app = create_app("ReflectVLM vlm_server", VERSION, settings=settings, ready_check=ready, lifespan=lifespan)
    registry = app.state.registry
    batcher = Batcher(
        lambda: slot.current,
        max_batch_size=settings.max_batch_size,
        max_wait_ms=settings.max_wait_ms,
        max_queue=settings.max_queue,
        registry=registry,
    )
    model_info = Gauge("reflectvlm_vlm_model_info", "the checkpoint being served (value 1)", ["version"],
                       registry=registry)
    reloads = Counter("reflectvlm_vlm_reloads", "checkpoint reloads, by result", ["result"], registry=registry)

    def swapped(new: VLMPolicy, old: VLMPolicy | None) -> None:
        slot.swap(new)
        if old is not None and old.model_version != new.model_version:
            with contextlib.suppress(KeyError):
                model_info.remove(old.model_version)
        model_info.labels(version=new.model_version).set(1)

    @app.exception_handler(Unavailable)
    async def _on_unavailable(_request: Request, exc: Unavailable) -> JSONResponse:
        return JSONResponse({"error": exc.message}, status_code=503, headers={"Retry-After": str(exc.retry_after)})

    @app.exception_handler(ChatInputError)
    async def _on_chat_input(_request: Request, exc: ChatInputError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422)

    def serving() -> VLMPolicy:
        current = slot.current
        if current is None:
            reason = slot.error or f"loading checkpoint {checkpoint_path}"
            raise Unavailable(f"no VLM checkpoint loaded: {reason}", retry_after=5)
        return current

    async def score(score_request) -> tuple[list[tuple[str, float]], str]:
        try:
            result = await batcher.submit(score_request)
        except QueueFull as exc:
            raise Unavailable(str(exc), retry_after=exc.retry_after) from exc
        except BatcherError as exc:
            raise Unavailable(str(exc), retry_after=1) from exc
        return result.ranked, result.model_version

    @app.post("/v1/propose", response_model=PolicyResponse, tags=["policy"], responses={**_INVALID, **_UNAVAILABLE})
    async def propose(req: ProposeRequest) -> PolicyResponse:
        """The next action from the goal and current images: every legal action
        scored under the model, best first."""
        started = time.perf_counter()
        serving()
        request = await asyncio.to_thread(propose_score_request, req, settings.image_max_side)
        ranked, version = await score(request)
        return policy_response(ranked, req.top_k, version, time.perf_counter() - started)

    @app.post("/v1/reflect", response_model=PolicyResponse, tags=["policy"], responses={**_INVALID, **_UNAVAILABLE})
    async def reflect(req: ReflectRequest) -> PolicyResponse:
        """The next action, revised after seeing the future the plan leads to."""
        started = time.perf_counter()
        serving()
        request = await asyncio.to_thread(reflect_score_request, req, settings.image_max_side)
        ranked, version = await score(request)
        return policy_response(ranked, req.top_k, version, time.perf_counter() - started)

    @app.post("/v1/chat/completions", response_model=ChatCompletionResponse, tags=["openai"],
              responses={**_INVALID, **_UNAVAILABLE})
    async def chat_completions(req: ChatCompletionRequest) -> ChatCompletionResponse:
        """OpenAI-compatible chat (greedy, no streaming, one choice). Images come as
        ``image_url`` data URLs; the text of the user messages is the prompt."""
        current = serving()
        inputs = await asyncio.to_thread(chat_inputs, req, settings.image_max_side)
        content = await asyncio.to_thread(current.generate, inputs.prompt, inputs.images, inputs.max_new_tokens)
        prompt_tokens = count_tokens(current, inputs.prompt)
        completion_tokens = count_tokens(current, content) if content else 0
        return ChatCompletionResponse(
            id=f"chatcmpl-{uuid.uuid4().hex}",
            created=int(time.time()),
            model=current.model_version,
            choices=[ChatChoice(index=0, message=ChatResponseMessage(content=content), finish_reason="stop")],
            usage=ChatUsage(prompt_tokens=prompt_tokens, completion_tokens=completion_tokens,
                            total_tokens=prompt_tokens + completion_tokens),
        )

    @app.get("/v1/models", response_model=ModelList, tags=["openai"], responses=_UNAVAILABLE)
    def models() -> ModelList:
        """The model being served (its id is the checkpoint's ``model_version``)."""
        return ModelList(data=[ModelCard(id=serving().model_version, owned_by=OWNER)])

    @app.post("/admin/reload", response_model=ReloadResponse, tags=["admin"], responses=_INVALID)
    async def reload(req: ReloadRequest) -> ReloadResponse:
        """Load another checkpoint directory, warm it up, and swap it in. A path
        that cannot be loaded is a 422 and the current model keeps serving."""
        path = settings.checkpoint_path(req.checkpoint)
        if not slot.reload_lock.acquire(blocking=False):
            raise ClientError(409, "another reload is in progress; try again when it has finished")
        try:
            old = slot.current
            try:
                new = await asyncio.to_thread(load_policy, path, True, settings.device, settings.dtype)
            except ModelLoadError as exc:
                reloads.labels("failed").inc()
                still = f"; still serving {old.model_version}" if old is not None else ""
                raise ClientError(422, f"cannot load checkpoint {req.checkpoint!r}: {exc}{still}") from exc
            swapped(new, old)
            slot.warmed = True
            reloads.labels("ok").inc()
            logger.info("reloaded: now serving %s (was %s)", new.model_version, old and old.model_version)
            return ReloadResponse(model_version=new.model_version,
                                  previous_version=old.model_version if old is not None else None,
                                  checkpoint=str(path))
        finally:
            slot.reload_lock.release()

    app.state.policy_slot = slot
    app.state.batcher = batcher
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (several worker processes)."""
    return create_vlm_app()
