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
import logging
import time

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import Counter

from services.common.actions import DONE
from services.common.model_app import INVALID, UNAVAILABLE, ModelApp
from services.common.schemas import ImagineRequest, ImagineResponse
from services.common.settings import DynamicsServerSettings, load_settings
from services.common.version import VERSION

from .model import DynamicsModel, ModelLoadError
from .service import (
    ImagineInputError,
    ImagineLimits,
    imagine_response,
    load_model,
    prepare_imagine,
    run_steps,
    warm_up_step,
)

logger = logging.getLogger("reflectvlm.dynamics")


def create_dynamics_app(settings: DynamicsServerSettings | None = None,
                        model: DynamicsModel | None = None) -> FastAPI:
    """The dynamics_server app. ``model`` serves as given (no checkpoint is loaded);
    otherwise ``settings.checkpoint`` loads at start-up."""
    settings = settings or load_settings(DynamicsServerSettings)
    limits = ImagineLimits.from_settings(settings)
    server = ModelApp(
        "ReflectVLM dynamics_server", VERSION, settings, what="dynamics", metrics_prefix="reflectvlm_dyn",
        load=lambda path: load_model(path, settings.device),
        warm_up=lambda current: run_steps(current, [warm_up_step()]),
        load_errors=(ModelLoadError,), model=model, logger=logger,
        batcher_options={"run": run_steps, "name": "dynamics", "metrics_prefix": "reflectvlm_dyn"},
    )
    app = server.app
    imagined = Counter("reflectvlm_dyn_imagined_images", "images imagined (chained steps count one each)",
                       registry=app.state.registry)

    @app.exception_handler(ImagineInputError)
    async def _on_input(_request: Request, exc: ImagineInputError) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=422)

    async def step(item):
        result = await server.submit(item)
        imagined.inc()
        return result.value, result.model_version

    @app.post("/v1/imagine", response_model=ImagineResponse, tags=["dynamics"],
              responses={**INVALID, **UNAVAILABLE})
    async def imagine(req: ImagineRequest) -> ImagineResponse:
        """The image after ``action`` (or after each of ``actions`` in turn, every
        imagined image the input of the next), imagined by the diffusion dynamics
        model. Deterministic for a seed (step k of a chain uses seed + k); ``done``
        changes nothing."""
        started = time.perf_counter()
        current = server.serving()
        prepared = await asyncio.to_thread(prepare_imagine, req, limits, current.sampling.num_inference_steps)
        image, frames, version = prepared.image, [], current.model_version
        for k, action in enumerate(prepared.actions):
            if action != DONE:
                image, version = await step(prepared.step(image, k))
            frames.append(image)
        return await asyncio.to_thread(imagine_response, prepared, frames, version, time.perf_counter() - started)

    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (several worker processes)."""
    return create_dynamics_app()
