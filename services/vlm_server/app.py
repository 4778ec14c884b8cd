"""HTTP routes of the vlm_server (DESIGN.md section 3.2). Routes translate wire
models and call :mod:`.service` and the batcher (:mod:`services.common.model_app`); nothing more.

* ``POST /v1/propose``, ``POST /v1/reflect``: constrained decoding over every legal
  action; concurrent calls share one forward pass (bounded wait, bounded queue; a
  full queue is a 503 with ``Retry-After``).
* ``POST /v1/chat/completions``, ``GET /v1/models``: an OpenAI-compatible subset. A
  chat waits in the same bounded queue as the score requests (full: 503 +
  ``Retry-After``); a prompt over ``max_prompt_chars`` is a 413. ``guided_choice``
  (vLLM's extra field) makes it a score request over those choices; ``stream=true``
  sends the answer as server-sent events (:func:`sse_events`), every error before
  the first event being an ordinary JSON error.
* ``POST /admin/reload``: load another checkpoint and swap it in; on failure the old
  one keeps serving.

The checkpoint loads in the background after start-up, so ``/healthz`` answers at
once and ``/readyz`` is 503 (with the reason) until the model is loaded and warmed up.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import AsyncIterator, Iterable

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel

from services.common.model_app import INVALID, UNAVAILABLE, ModelApp
from services.common.schemas import (
    ChatCompletionRequest,
    ChatCompletionResponse,
    ErrorResponse,
    ModelCard,
    ModelList,
    PerceiveRequest,
    PerceiveResponse,
    PolicyResponse,
    ProposeRequest,
    ReflectRequest,
)
from services.common.settings import VLMServerSettings, env_var, load_settings
from services.common.version import VERSION

from .model import ModelLoadError, PerceptionUnavailable, VLMPolicy
from .service import (
    ChatInputError,
    GenerateRequest,
    PromptTooLong,
    answer_pieces,
    chat_chunks,
    chat_inputs,
    chat_response,
    chat_score_request,
    load_policy,
    perceive_response,
    policy_response,
    propose_score_request,
    read_request,
    reflect_score_request,
    run_batch,
    warm_up_request,
)

OWNER = "reflectvlm"
TOO_LONG = {413: {"model": ErrorResponse, "description": "the prompt is longer than the server's limit"}}
# one server-sent event, as OpenAPI 3.2 and schemathesis read an event stream: its fields
SSE_SCHEMA = {"type": "object", "required": ["data"],
              "description": "one server-sent event: 'data: <chat.completion.chunk JSON>' events, then 'data: [DONE]'",
              "properties": {"data": {"type": "string", "description": "a chat.completion.chunk as JSON, or [DONE]"},
                             "event": {"type": "string"}, "id": {"type": "string"}, "retry": {"type": "integer"}}}
STREAM = {200: {"content": {"text/event-stream": {"schema": SSE_SCHEMA}},
                "description": "a completion; with stream=true, server-sent events: chat.completion.chunk "
                               "objects, then [DONE]"}}
SSE_HEADERS = {"Cache-Control": "no-cache", "X-Accel-Buffering": "no"}  # no proxy buffering of the events
logger = logging.getLogger("reflectvlm.vlm")


async def sse_events(chunks: Iterable[BaseModel]) -> AsyncIterator[str]:
    """``chunks`` as server-sent events, ended by ``data: [DONE]``. An error while
    streaming (the status line is gone) is one last ``data: {"error": ...}`` event
    before ``[DONE]``, so a client sees why rather than a cut connection."""
    try:
        for chunk in chunks:
            yield f"data: {chunk.model_dump_json()}\n\n"
    except Exception as exc:
        logger.error("chat stream failed after it started", exc_info=True)
        error = {"message": f"the stream failed: {type(exc).__name__}: {exc}", "type": "internal_error"}
        yield f"data: {json.dumps({'error': error})}\n\n"
    yield "data: [DONE]\n\n"


def create_vlm_app(settings: VLMServerSettings | None = None, policy: VLMPolicy | None = None) -> FastAPI:
    """The vlm_server app. ``policy`` serves as given (no checkpoint is loaded);
    otherwise ``settings.checkpoint`` loads at start-up."""
    settings = settings or load_settings(VLMServerSettings)
    server = ModelApp(
        "ReflectVLM vlm_server", VERSION, settings, what="VLM", metrics_prefix="reflectvlm_vlm",
        load=lambda path: load_policy(path, True, settings.device, settings.dtype),
        warm_up=lambda current: current.score([warm_up_request()]),
        load_errors=(ModelLoadError,), model=policy, logger=logger,
        batcher_options={"run": run_batch},  # chats (GenerateRequest) share the queue and its limit
    )
    app = server.app
    serving = server.serving
    prompt_limit_var = env_var(VLMServerSettings, "max_prompt_chars")

    @app.exception_handler(ChatInputError)
    async def _on_chat_input(_request: Request, exc: ChatInputError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422)

    @app.exception_handler(PromptTooLong)
    async def _on_prompt_too_long(_request: Request, exc: PromptTooLong) -> JSONResponse:
        return JSONResponse({"error": f"{exc} (the server's {prompt_limit_var}); send a shorter prompt"},
                            status_code=413)

    async def score(score_request) -> tuple[list[tuple[str, float]], str]:
        result = await server.submit(score_request)
        return result.ranked, result.model_version

    @app.post("/v1/propose", response_model=PolicyResponse, tags=["policy"], responses={**INVALID, **UNAVAILABLE})
    async def propose(req: ProposeRequest) -> PolicyResponse:
        """The next action from the goal and current images: every legal action
        scored under the model, best first."""
        started = time.perf_counter()
        serving()
        request = await asyncio.to_thread(propose_score_request, req, settings.image_max_side)
        ranked, version = await score(request)
        return policy_response(ranked, req.top_k, version, time.perf_counter() - started)

    @app.post("/v1/reflect", response_model=PolicyResponse, tags=["policy"], responses={**INVALID, **UNAVAILABLE})
    async def reflect(req: ReflectRequest) -> PolicyResponse:
        """The next action, revised after seeing the future the plan leads to."""
        started = time.perf_counter()
        serving()
        request = await asyncio.to_thread(reflect_score_request, req, settings.image_max_side)
        ranked, version = await score(request)
        return policy_response(ranked, req.top_k, version, time.perf_counter() - started)

    @app.exception_handler(PerceptionUnavailable)
    async def _on_no_perception(_request: Request, exc: PerceptionUnavailable) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422)

    @app.post("/v1/perceive", response_model=PerceiveResponse, tags=["policy"], responses={**INVALID, **UNAVAILABLE})
    async def perceive(req: PerceiveRequest) -> PerceiveResponse:
        """What the policy's vision tower reads in a frame: per colour asked for, the
        chances that it shows, sits at its goal, is held, stands upright, is misplaced.
        A checkpoint whose tower reads no concepts answers 422."""
        started = time.perf_counter()
        serving()
        request = await asyncio.to_thread(read_request, req, settings.image_max_side)
        result = await server.submit(request)
        return perceive_response(result.value, req.colors, result.model_version, time.perf_counter() - started)

    @app.post("/v1/chat/completions", response_model=ChatCompletionResponse, tags=["openai"],
              responses={**STREAM, **INVALID, **TOO_LONG, **UNAVAILABLE})
    async def chat_completions(req: ChatCompletionRequest):
        """OpenAI-compatible chat (greedy, one choice). Images come as ``image_url``
        data URLs; the text of the user messages is the prompt. With ``guided_choice``
        the answer is the best of those choices, scored as ``/v1/propose`` scores the
        legal actions. ``stream=true``: server-sent ``chat.completion.chunk`` events
        (role, the answer token by token, ``finish_reason``, the usage with
        ``stream_options.include_usage``), then ``data: [DONE]``. Chats wait in the
        same bounded queue as propose and reflect."""
        current = serving()
        inputs = await asyncio.to_thread(chat_inputs, req, settings.image_max_side, settings.max_prompt_chars)
        if inputs.choices is None:
            result = await server.submit(GenerateRequest(inputs.prompt, inputs.images, inputs.max_new_tokens))
            content = result.value
        else:
            result = await server.submit(chat_score_request(inputs))
            content = result.ranked[0][0]
        reply, pieces = await asyncio.to_thread(
            lambda: (chat_response(current, inputs.prompt, content, result.model_version),
                     answer_pieces(current, content) if req.stream else []))
        if not req.stream:
            return reply
        include_usage = bool(req.stream_options and req.stream_options.include_usage)
        return StreamingResponse(sse_events(chat_chunks(reply, pieces, include_usage)),
                                 media_type="text/event-stream", headers=SSE_HEADERS)

    @app.get("/v1/models", response_model=ModelList, tags=["openai"], responses=UNAVAILABLE)
    def models() -> ModelList:
        """The model being served (its id is the checkpoint's ``model_version``)."""
        return ModelList(data=[ModelCard(id=serving().model_version, owned_by=OWNER)])

    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (several worker processes)."""
    return create_vlm_app()
