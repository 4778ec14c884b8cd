"""HTTP routes of the dynamics_server (DESIGN.md section 3.3). Routes translate wire
models and call :mod:`.service` and the batcher; nothing more.

* ``POST /v1/imagine``: I_t, a_t -> I_{t+1} with the diffusion dynamics model; a list
  of actions chains the steps (each imagined image the input of the next). Every
  step of every concurrent request goes through one queue and concurrent steps are
  sampled in one pipeline call (bounded wait, bounded queue: a full queue is a 503
  with ``Retry-After``).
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
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import Counter, Gauge

from services.common.actions import DONE
from services.common.http import ClientError, NotReady, create_app
from services.common.schemas import ErrorResponse, ImagineRequest, ImagineResponse, ReloadRequest, ReloadResponse
from services.common.settings import DynamicsServerSettings, load_settings
from services.vlm_server.batching import Batcher, BatcherError, QueueFull

from .model import DynamicsModel, ModelLoadError
from .service import (
    ImagineInputError,
    ImagineLimits,
    ModelSlot,
    imagine_response,
    load_model,
    prepare_imagine,
    run_steps,
    warm_up_step,
)

VERSION = "0.1.0"
logger = logging.getLogger("reflectvlm.dynamics")

_UNAVAILABLE = {503: {"model": ErrorResponse, "description": "queue full or no model loaded (see Retry-After)"}}
_INVALID = {422: {"model": ErrorResponse, "description": "invalid request: the message says what was expected"}}


class Unavailable(Exception):
    """Answered 503 with ``Retry-After``: the server cannot serve this now."""

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after


def create_dynamics_app(settings: DynamicsServerSettings | None = None,
                        model: DynamicsModel | None = None) -> FastAPI:
    """The dynamics_server app. ``model`` serves as given (no checkpoint is loaded);
    otherwise ``settings.checkpoint`` loads at start-up."""
    settings = settings or load_settings(DynamicsServerSettings)
    slot = ModelSlot(model)
    limits = ImagineLimits.from_settings(settings)
    checkpoint_path = settings.checkpoint_path()
    startup: list[asyncio.Task] = []

    async def initial_load() -> None:
        try:
            if slot.current is None:
                loaded = await asyncio.to_thread(load_model, checkpoint_path, settings.device)
                if slot.current is None:  # unless a reload won the race
                    swapped(loaded, None)
            else:
                await asyncio.to_thread(run_steps, slot.current, [warm_up_step()])
                swapped(slot.current, None)
            slot.warmed = True
            logger.info("serving %s", slot.current.model_version)
        except ModelLoadError as exc:
            slot.error = str(exc)
            logger.error("cannot load the dynamics checkpoint: %s", exc)
        except Exception as exc:  # stay up and say why on /readyz
            slot.error = f"warm-up failed: {type(exc).__name__}: {exc}"
            logger.exception("dynamics warm-up failed")

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        import torch

        torch.set_num_threads(settings.torch_threads)
        torch.set_flush_denormal(True)
        await batcher.start()
        startup.append(asyncio.create_task(initial_load(), name="dynamics-initial-load"))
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

    app = create_app("ReflectVLM dynamics_server", VERSION, settings=settings, ready_check=ready, lifespan=lifespan)
    registry = app.state.registry
    batcher = Batcher(
        lambda: slot.current,
        max_batch_size=settings.max_batch_size,
        max_wait_ms=settings.max_wait_ms,
        max_queue=settings.max_queue,
        registry=registry,
        run=run_steps,
        name="dynamics",
        metrics_prefix="reflectvlm_dyn",
    )
    model_info = Gauge("reflectvlm_dyn_model_info", "the checkpoint being served (value 1)", ["version"],
                       registry=registry)
    reloads = Counter("reflectvlm_dyn_reloads", "checkpoint reloads, by result", ["result"], registry=registry)
    imagined = Counter("reflectvlm_dyn_imagined_images", "images imagined (chained steps count one each)",
                       registry=registry)

    def swapped(new: DynamicsModel, old: DynamicsModel | None) -> None:
        slot.swap(new)
        if old is not None and old.model_version != new.model_version:
            with contextlib.suppress(KeyError):
                model_info.remove(old.model_version)
        model_info.labels(version=new.model_version).set(1)

    @app.exception_handler(Unavailable)
    async def _on_unavailable(_request: Request, exc: Unavailable) -> JSONResponse:
        return JSONResponse({"error": exc.message}, status_code=503, headers={"Retry-After": str(exc.retry_after)})

    @app.exception_handler(ImagineInputError)
    async def _on_input(_request: Request, exc: ImagineInputError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422)

    def serving() -> DynamicsModel:
        current = slot.current
        if current is None:
            reason = slot.error or f"loading checkpoint {checkpoint_path}"
            raise Unavailable(f"no dynamics checkpoint loaded: {reason}", retry_after=5)
        return current

    async def step(item):
        try:
            result = await batcher.submit(item)
        except QueueFull as exc:
            raise Unavailable(str(exc), retry_after=exc.retry_after) from exc
        except BatcherError as exc:
            raise Unavailable(str(exc), retry_after=1) from exc
        imagined.inc()
        return result.value, result.model_version

    @app.post("/v1/imagine", response_model=ImagineResponse, tags=["dynamics"],
              responses={**_INVALID, **_UNAVAILABLE})
    async def imagine(req: ImagineRequest) -> ImagineResponse:
        """The image after ``action`` (or after each of ``actions`` in turn, every
        imagined image the input of the next), imagined by the diffusion dynamics
        model. Deterministic for a seed (step k of a chain uses seed + k); ``done``
        changes nothing."""
        started = time.perf_counter()
        current = serving()
        prepared = await asyncio.to_thread(prepare_imagine, req, limits, current.sampling.num_inference_steps)
        image, frames, version = prepared.image, [], current.model_version
        for k, action in enumerate(prepared.actions):
            if action != DONE:
                image, version = await step(prepared.step(image, k))
            frames.append(image)
        return await asyncio.to_thread(imagine_response, prepared, frames, version, time.perf_counter() - started)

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
                new = await asyncio.to_thread(load_model, path, settings.device)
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

    app.state.model_slot = slot
    app.state.batcher = batcher
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (several worker processes)."""
    return create_dynamics_app()
