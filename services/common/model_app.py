"""What the two model servers (vlm_server, dynamics_server) share around their
routes: the served model in a :class:`~services.common.slot.ModelSlot`, loaded in the
background after start-up (``/healthz`` answers at once, ``/readyz`` is 503 with the
reason until the model is loaded and warmed up), the batcher every request goes
through, the model-version gauge, and ``POST /admin/reload`` (on failure the old
model keeps serving). Each server adds its own routes to :attr:`ModelApp.app`.

Reloading is guarded: it needs the bearer token when one is set, is off without one
unless ``allow_unauthenticated_reload`` is set (403 naming the setting), and loads
only checkpoints under ``reload_roots`` (403 otherwise, saying nothing of whether a
path outside them exists).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import Callable, Sequence
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, Request
from fastapi.responses import JSONResponse
from prometheus_client import Counter, Gauge

from .batching import Batcher, BatcherError, QueueFull
from .http import ClientError, NotReady, create_app
from .schemas import ErrorResponse, ReloadRequest, ReloadResponse
from .settings import env_var
from .slot import ModelSlot

UNAVAILABLE = {503: {"model": ErrorResponse, "description": "queue full or no model loaded (see Retry-After)"}}
INVALID = {422: {"model": ErrorResponse, "description": "invalid request: the message says what was expected"}}
FORBIDDEN = {403: {"model": ErrorResponse, "description": "reloads are disabled, or the checkpoint is outside the "
                   "reload roots"}}
RELOADING = {409: {"model": ErrorResponse, "description": "another reload is in progress: try again when it has "
                   "finished"}}


class OutsideReloadRoots(ValueError):
    """A checkpoint path that is not under any reload root (or cannot be resolved)."""


def reload_target(requested: str, roots: Sequence[Path]) -> Path:
    """The real path of the checkpoint ``requested`` when it lies under one of ``roots``.

    Symlinks and ``..`` are resolved before the check, so neither leads out. A
    relative path resolves under each root in turn; the first that is a directory wins
    (else the first under its root, which the loader then says is missing). No ``~``
    expansion: ``~x`` is a name under a root. Raises :class:`OutsideReloadRoots` with
    no word on whether the path exists, so the answer tells nothing about the host's
    files outside the roots."""
    real_roots = []
    for root in roots:
        with contextlib.suppress(OSError, RuntimeError, ValueError):
            real_roots.append(root.resolve())
    if not requested or "\x00" in requested:
        raise OutsideReloadRoots(requested)
    path = Path(requested)
    candidates = [path] if path.is_absolute() else [root / path for root in real_roots]
    inside = []
    for candidate in candidates:
        try:
            real = candidate.resolve()
            real.exists()  # a name the OS refuses (too long) raises here, not later in the loader
        except (OSError, RuntimeError, ValueError):  # a symlink loop, a name too long
            continue
        if any(real == root or real.is_relative_to(root) for root in real_roots):
            inside.append(real)
    if not inside:
        raise OutsideReloadRoots(requested)
    return next((real for real in inside if real.is_dir()), inside[0])


class Unavailable(Exception):
    """Answered 503 with ``Retry-After``: the server cannot serve this now."""

    def __init__(self, message: str, retry_after: int = 1) -> None:
        super().__init__(message)
        self.message = message
        self.retry_after = retry_after


class ModelApp:
    """One model server's app, slot and batcher.

    ``load(path)`` loads and warms up a checkpoint (raising one of ``load_errors``
    when it cannot); ``warm_up(model)`` warms up a model given at construction;
    ``what`` names the model in messages ("VLM", "dynamics"); ``metrics_prefix``
    names its gauges (``<prefix>_model_info``, ``<prefix>_reloads``)."""

    def __init__(self, title: str, version: str, settings: Any, *, what: str, metrics_prefix: str,
                 load: Callable[[Any], Any], warm_up: Callable[[Any], Any], load_errors: tuple[type, ...],
                 model: Any | None = None, logger: logging.Logger | None = None,
                 batcher_options: dict[str, Any] | None = None) -> None:
        self.settings = settings
        self.what = what
        self.slot = ModelSlot(model)
        self.checkpoint_path = settings.checkpoint_path()
        self._load, self._warm_up, self._load_errors = load, warm_up, load_errors
        self._startup: list[asyncio.Task] = []
        self.logger = logger or logging.getLogger("reflectvlm")
        self.app = create_app(title, version, settings=settings, ready_check=self._ready, lifespan=self._lifespan)
        registry = self.app.state.registry
        self.batcher = Batcher(lambda: self.slot.current, max_batch_size=settings.max_batch_size,
                               max_wait_ms=settings.max_wait_ms, max_queue=settings.max_queue, registry=registry,
                               **(batcher_options or {}))
        self.model_info = Gauge(f"{metrics_prefix}_model_info", "the checkpoint being served (value 1)", ["version"],
                                registry=registry)
        self.reloads = Counter(f"{metrics_prefix}_reloads", "checkpoint reloads, by result", ["result"],
                               registry=registry)
        self.app.add_exception_handler(Unavailable, _on_unavailable)
        self._add_reload_route()
        self.app.state.batcher = self.batcher
        self.app.state.model_slot = self.slot

    # ------------------------------------------------------------------ serving

    def serving(self) -> Any:
        """The model being served, or :class:`Unavailable` (503) with the reason."""
        current = self.slot.current
        if current is None:
            reason = self.slot.error or f"loading checkpoint {self.checkpoint_path}"
            raise Unavailable(f"no {self.what} checkpoint loaded: {reason}", retry_after=5)
        return current

    async def submit(self, item: Any) -> Any:
        """``item`` through the batcher; a full queue or a stopped batcher is a 503."""
        try:
            return await self.batcher.submit(item)
        except QueueFull as exc:
            raise Unavailable(str(exc), retry_after=exc.retry_after) from exc
        except BatcherError as exc:
            raise Unavailable(str(exc), retry_after=1) from exc

    def _swapped(self, new: Any, old: Any | None) -> None:
        self.slot.swap(new)
        if old is not None and old.model_version != new.model_version:
            with contextlib.suppress(KeyError):
                self.model_info.remove(old.model_version)
        self.model_info.labels(version=new.model_version).set(1)

    # ------------------------------------------------------------------ start-up

    async def _initial_load(self) -> None:
        slot = self.slot
        try:
            if slot.current is None:
                loaded = await asyncio.to_thread(self._load, self.checkpoint_path)
                if slot.current is None:  # unless a reload won the race
                    self._swapped(loaded, None)
            else:
                await asyncio.to_thread(self._warm_up, slot.current)
                self._swapped(slot.current, None)
            slot.warmed = True
            self.logger.info("serving %s", slot.current.model_version)
        except self._load_errors as exc:
            slot.error = str(exc)
            self.logger.error("cannot load the %s checkpoint: %s", self.what, exc)
        except Exception as exc:  # stay up and say why on /readyz
            slot.error = f"warm-up failed: {type(exc).__name__}: {exc}"
            self.logger.exception("%s warm-up failed", self.what)

    @asynccontextmanager
    async def _lifespan(self, _app: FastAPI):
        import torch

        torch.set_num_threads(self.settings.torch_threads)
        torch.set_flush_denormal(True)  # denormal activations made elementwise ops ~3x slower on CPU
        await self.batcher.start()
        self._startup.append(asyncio.create_task(self._initial_load(), name=f"{self.what}-initial-load"))
        try:
            yield
        finally:
            for task in self._startup:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
            await self.batcher.stop()

    def _ready(self) -> bool:
        slot = self.slot
        if slot.current is None:
            if slot.error:  # no load is under way: only a reload (POST /admin/reload) can make it ready
                raise NotReady(f"no checkpoint loaded: {slot.error}", final=True)
            raise NotReady(f"loading checkpoint {self.checkpoint_path}")
        if not slot.warmed:
            raise NotReady(f"warming up {slot.current.model_version}")
        return True

    # ------------------------------------------------------------------ reload

    def _reload_allowed(self) -> None:
        """A dependency of the reload route (runs before the body is read): without a
        token, reloads are off unless the settings allow them."""
        settings = self.settings
        if settings.auth_token is None and not settings.allow_unauthenticated_reload:
            cls = type(settings)
            raise ClientError(
                403,
                f"POST /admin/reload is disabled: this server has no bearer token. Set {env_var(cls, 'auth_token')} "
                "and send it as 'Authorization: Bearer <token>', or set "
                f"{env_var(cls, 'allow_unauthenticated_reload')}=true to allow reloads without one",
            )

    def _reload_path(self, requested: str) -> Path:
        roots = self.settings.reload_root_paths()
        try:
            return reload_target(requested, roots)
        except OutsideReloadRoots:
            self.reloads.labels("refused").inc()
            listed = ", ".join(str(r) for r in roots) or "none configured"
            var = env_var(type(self.settings), "reload_roots")
            raise ClientError(
                403,
                f"checkpoint {requested!r} is not under the reload roots ({listed}): POST /admin/reload loads only "
                f"checkpoints there (a relative path resolves under them); add its directory to {var}",
            ) from None

    def _add_reload_route(self) -> None:
        slot = self.slot

        @self.app.post("/admin/reload", response_model=ReloadResponse, tags=["admin"],
                       responses={**INVALID, **FORBIDDEN, **RELOADING},
                       dependencies=[Depends(self._reload_allowed)])
        async def reload(req: ReloadRequest) -> ReloadResponse:
            """Load another checkpoint directory (under the reload roots), warm it up,
            and swap it in. A path outside the roots is a 403, one that cannot be
            loaded a 422, and the current model keeps serving."""
            path = await asyncio.to_thread(self._reload_path, req.checkpoint)
            if not slot.reload_lock.acquire(blocking=False):
                raise ClientError(409, "another reload is in progress; try again when it has finished")
            try:
                old = slot.current
                try:
                    new = await asyncio.to_thread(self._load, path)
                except self._load_errors as exc:
                    self.reloads.labels("failed").inc()
                    still = f"; still serving {old.model_version}" if old is not None else ""
                    raise ClientError(422, f"cannot load checkpoint {req.checkpoint!r}: {exc}{still}") from exc
                self._swapped(new, old)
                slot.warmed = True
                self.reloads.labels("ok").inc()
                self.logger.info("reloaded: now serving %s (was %s)", new.model_version, old and old.model_version)
                return ReloadResponse(model_version=new.model_version,
                                      previous_version=old.model_version if old is not None else None,
                                      checkpoint=str(path))
            finally:
                slot.reload_lock.release()


async def _on_unavailable(_request: Request, exc: Unavailable) -> JSONResponse:
    return JSONResponse({"error": exc.message}, status_code=503, headers={"Retry-After": str(exc.retry_after)})


__all__ = ["FORBIDDEN", "INVALID", "UNAVAILABLE", "ModelApp", "OutsideReloadRoots", "Unavailable", "reload_target"]
