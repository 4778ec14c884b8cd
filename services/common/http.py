"""HTTP helpers every service uses: app factory, probes, metrics, request ids, error
shapes, JSON-lines logging and the uvicorn runner.

Routes stay thin: they translate the wire models and call pure logic. Errors leave
every service in one shape:

* validation error -> 422 ``{"error": "invalid request", "detail": [{"field", "message", "got"}]}``
  (``got`` echoes what came, JSON-safe: NaN and Infinity as the strings ``"NaN"``, ``"Infinity"``)
* :class:`ClientError` -> its status, ``{"error": message[, "detail": ...]}``
* :class:`~services.common.actions.ActionError` / :class:`~services.common.images.ImageError`
  escaping a route -> 422 ``{"error": message, "detail": {"got", "valid"}}``
* anything unexpected -> 500 ``{"error": "internal error", "request_id": ...}``, traceback logged,
  the process keeps serving.

The probes never wait behind the routes' work: ``/healthz`` answers on the event
loop, ``/readyz`` and ``/metrics`` run on a :class:`ThreadLane` of their own.

Every app's OpenAPI document describes these bodies (:func:`document_errors`), not
FastAPI's default ``HTTPValidationError``. ``/docs`` (Swagger UI) and ``/redoc`` load
their scripts and styles from this server (:func:`add_offline_docs`), not a CDN, so
they work offline.
"""

from __future__ import annotations

import asyncio
import contextvars
import functools
import hmac
import importlib.resources
import json
import logging
import math
import re
import sys
import time
import traceback
import uuid
import weakref
from collections.abc import Awaitable, Callable, Mapping
from pathlib import Path
from typing import Any, TextIO, TypeVar

import anyio
import anyio.to_thread
from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_redoc_html, get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import HTMLResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from starlette.exceptions import HTTPException as StarletteHTTPException

from .actions import ActionError
from .images import ImageError
from .schemas import ErrorResponse, ReadinessResponse, ResponseModel, ValidationErrorResponse
from .settings import ServiceSettings

logger = logging.getLogger("reflectvlm.http")
T = TypeVar("T")

REQUEST_ID_HEADER = "X-Request-Id"
_request_id: contextvars.ContextVar[str | None] = contextvars.ContextVar("reflectvlm_request_id", default=None)
_VALID_REQUEST_ID = re.compile(r"^[A-Za-z0-9._:\-]{1,128}$")
# Routes that never need the bearer token (probes and scraping).
PUBLIC_PATHS = frozenset({"/healthz", "/readyz", "/metrics"})
UNMATCHED_ROUTE = "<unmatched>"
LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)


def get_request_id() -> str | None:
    """The id of the request being served in this context (``None`` outside a request)."""
    return _request_id.get()


class ClientError(ValueError):
    """Raise from a route for a client mistake: answered with ``status_code`` and
    ``{"error": message}`` (plus ``detail`` when given)."""

    def __init__(self, status_code: int, message: str, detail: Any = None) -> None:
        if not 400 <= status_code <= 499:
            raise ValueError(f"ClientError needs a 4xx status, got {status_code}")
        super().__init__(message)
        self.status_code = status_code
        self.message = message
        self.detail = detail


class NotReady(Exception):
    """Raise from a ready check to answer /readyz with 503 and this reason. ``final``:
    the service will not become ready by itself (e.g. its checkpoint failed to load),
    so whoever waits for it can stop waiting; /readyz says ``"final": true``."""

    def __init__(self, reason: str = "", final: bool = False) -> None:
        super().__init__(reason)
        self.final = final


# --- thread lanes -------------------------------------------------------------


class ThreadLane:
    """Blocking calls on worker threads, at most ``threads`` at a time, apart from
    the pool that sync (``def``) routes share (anyio's default limiter, 40 threads).

    A route that awaits :meth:`run` never waits for a thread behind other work, and
    other work never waits behind it: the probes have a lane of their own, so a
    worker whose simulation calls fill every thread still answers ``/healthz`` and
    ``/readyz``; the sim worker's simulation calls have theirs. Calls beyond
    ``threads`` wait as coroutines (no thread each), first come first served.
    """

    def __init__(self, name: str, threads: int) -> None:
        if threads < 1:
            raise ValueError(f"a thread lane needs at least 1 thread, got {threads}")
        self.name = name
        self.threads = threads
        # one limiter per event loop (a limiter is bound to the loop it is used on)
        self._limiters: weakref.WeakKeyDictionary[asyncio.AbstractEventLoop, anyio.CapacityLimiter] = (
            weakref.WeakKeyDictionary()
        )

    def _limiter(self) -> anyio.CapacityLimiter:
        loop = asyncio.get_running_loop()
        limiter = self._limiters.get(loop)
        if limiter is None:
            limiter = self._limiters[loop] = anyio.CapacityLimiter(self.threads)
        return limiter

    async def run(self, fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
        """``fn(*args, **kwargs)`` on a thread of this lane (the request's context,
        e.g. its request id, goes with it)."""
        return await anyio.to_thread.run_sync(functools.partial(fn, *args, **kwargs), limiter=self._limiter())


PROBE_THREADS = 2  # /readyz checks and /metrics collection (either may do I/O, e.g. a Redis ping)


# --- metrics ----------------------------------------------------------------


class HttpMetrics:
    """The per-app Prometheus metrics. Services register their own metrics (batch
    sizes, queue depth) on ``app.state.registry``."""

    def __init__(self, registry: CollectorRegistry) -> None:
        self.registry = registry
        self.requests = Counter(
            "reflectvlm_http_requests",
            "HTTP requests served, by route template, method and status",
            ["route", "method", "status"],
            registry=registry,
        )
        self.latency = Histogram(
            "reflectvlm_http_request_duration_seconds",
            "HTTP request latency in seconds, by route template",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.in_flight = Gauge(
            "reflectvlm_http_requests_in_flight", "HTTP requests being served now", registry=registry
        )


def _route_template(scope: Mapping[str, Any]) -> str:
    route = scope.get("route")
    path = getattr(route, "path", None)
    return path if isinstance(path, str) else UNMATCHED_ROUTE


# --- middleware -------------------------------------------------------------


def _json_body(status: int, body: dict[str, Any], request_id: str) -> tuple[dict[str, Any], dict[str, Any]]:
    payload = json.dumps(body).encode()
    start = {
        "type": "http.response.start",
        "status": status,
        "headers": [
            (b"content-type", b"application/json"),
            (b"content-length", str(len(payload)).encode()),
            (REQUEST_ID_HEADER.lower().encode(), request_id.encode()),
        ],
    }
    return start, {"type": "http.response.body", "body": payload}


class _BodyTooLarge(StarletteHTTPException):
    """Raised from ``receive``: an HTTPException, so a route reading its body answers
    413 through the app's handler (FastAPI would turn other errors into a 400)."""

    def __init__(self, limit: int) -> None:
        super().__init__(413, f"request body too large: more than {limit} bytes sent, at most {limit} allowed")
        self.limit = limit


class RequestContextMiddleware:
    """Pure ASGI middleware: request id (header in, header out, contextvar),
    metrics, body-size and bearer-token checks, and the last-resort 500."""

    def __init__(self, app: Any, metrics: HttpMetrics, settings: ServiceSettings | None = None) -> None:
        self.app = app
        self.metrics = metrics
        self.max_body_bytes = getattr(settings, "max_body_bytes", None)
        token = getattr(settings, "auth_token", None)
        self.auth_token = token.get_secret_value() if token is not None else None

    def _limited(self, receive: Callable[[], Awaitable[Any]]) -> Callable[[], Awaitable[Any]]:
        """``receive`` that counts body bytes, so a body without Content-Length is bounded too."""
        if self.max_body_bytes is None:
            return receive
        limit, seen = self.max_body_bytes, [0]

        async def counted() -> Any:
            message = await receive()
            if message.get("type") == "http.request":
                seen[0] += len(message.get("body", b""))
                if seen[0] > limit:
                    raise _BodyTooLarge(limit)
            return message

        return counted

    async def __call__(
        self, scope: dict[str, Any], receive: Callable[[], Awaitable[Any]], send: Callable[[Any], Awaitable[None]]
    ) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        incoming = headers.get(REQUEST_ID_HEADER.lower(), "")
        request_id = incoming if _VALID_REQUEST_ID.match(incoming) else uuid.uuid4().hex
        token = _request_id.set(request_id)
        method = scope.get("method", "")
        started = time.perf_counter()
        state = {"status": 500, "started": False}
        rid_header = (REQUEST_ID_HEADER.lower().encode(), request_id.encode())

        async def send_with_id(message: Any) -> None:
            if message["type"] == "http.response.start":
                state["status"] = message["status"]
                state["started"] = True
                hdrs = [h for h in message.get("headers", []) if h[0].lower() != rid_header[0]]
                message = {**message, "headers": [*hdrs, rid_header]}
            await send(message)

        async def reply(status: int, body: dict[str, Any]) -> None:
            start, body_msg = _json_body(status, body, request_id)
            state["status"] = status
            state["started"] = True
            await send(start)
            await send(body_msg)

        self.metrics.in_flight.inc()
        try:
            length = headers.get("content-length")
            if (
                self.max_body_bytes is not None
                and length is not None
                and length.isdigit()
                and int(length) > self.max_body_bytes
            ):
                await reply(
                    413, {"error": f"request body too large: {length} bytes, at most {self.max_body_bytes} allowed"}
                )
                return
            if self.auth_token is not None and scope.get("path") not in PUBLIC_PATHS:
                auth = headers.get("authorization", "")
                scheme, _, given = auth.partition(" ")
                if scheme.lower() != "bearer" or not hmac.compare_digest(
                    given.strip().encode(), self.auth_token.encode()
                ):
                    await reply(
                        401, {"error": "missing or wrong bearer token: expected 'Authorization: Bearer <token>'"}
                    )
                    return
            await self.app(scope, self._limited(receive), send_with_id)
        except _BodyTooLarge as exc:  # a chunked body (no Content-Length) that grew past the limit
            if not state["started"]:
                await reply(413, {"error": exc.detail})
        except Exception:
            logger.error(
                "unhandled error in %s %s",
                method,
                scope.get("path"),
                exc_info=True,
                extra={"route": _route_template(scope), "method": method},
            )
            if not state["started"]:
                await reply(500, {"error": "internal error", "request_id": request_id})
        finally:
            elapsed = time.perf_counter() - started
            route = _route_template(scope)
            self.metrics.in_flight.dec()
            self.metrics.requests.labels(route=route, method=method, status=str(state["status"])).inc()
            self.metrics.latency.labels(route=route).observe(elapsed)
            logger.info(
                "%s %s %s %.1fms",
                method,
                scope.get("path"),
                state["status"],
                elapsed * 1000,
                extra={
                    "route": route,
                    "method": method,
                    "status": state["status"],
                    "duration_ms": round(elapsed * 1000, 3),
                },
            )
            _request_id.reset(token)


# --- error handlers ---------------------------------------------------------


def json_safe(value: Any) -> Any:
    """``value`` (already JSON-like) with every non-finite float as the string JSON
    spells it nowhere but Python's parser accepts: ``"NaN"``, ``"Infinity"``,
    ``"-Infinity"``. Strict JSON cannot carry them, so an error echoing them would
    fail to serialise."""
    if isinstance(value, float) and not math.isfinite(value):
        return "NaN" if math.isnan(value) else ("Infinity" if value > 0 else "-Infinity")
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    return value


def _brief(value: Any, limit: int = 200) -> Any:
    """A JSON-safe, size-bounded echo of what a client sent."""
    try:
        value = json_safe(jsonable_encoder(value))
    except Exception:
        value = repr(value)
    if isinstance(value, (bool, int, float)) or value is None:
        return value
    if isinstance(value, str):
        return value if len(value) <= limit else value[: limit - 3] + "..."
    text = json.dumps(value)
    return value if len(text) <= limit else text[: limit - 3] + "..."


def _readable_message(err: Mapping[str, Any]) -> str:
    kind = err.get("type", "")
    msg = str(err.get("msg", "invalid value"))
    if kind == "missing":
        return "field required"
    if kind == "extra_forbidden":
        return "unknown field (not part of this request; check the spelling)"
    if kind == "json_invalid":
        ctx = err.get("ctx") or {}
        return f"invalid JSON: {ctx.get('error', msg)}"
    return msg.removeprefix("Value error, ")


def validation_detail(errors: list[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Pydantic errors as ``[{"field": "body.task.seed", "message": ..., "got": ...}]``."""
    out = []
    for err in errors:
        kind = err.get("type", "")
        item = {
            "field": ".".join(str(p) for p in err.get("loc", ())),
            "message": _readable_message(err),
            "got": None if kind == "missing" else _brief(err.get("input")),
        }
        out.append(item)
    return out


async def _on_validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    return JSONResponse(
        status_code=422, content={"error": "invalid request", "detail": validation_detail(list(exc.errors()))}
    )


async def _on_client_error(request: Request, exc: ClientError) -> JSONResponse:
    body: dict[str, Any] = {"error": exc.message}
    if exc.detail is not None:
        body["detail"] = json_safe(jsonable_encoder(exc.detail))
    return JSONResponse(status_code=exc.status_code, content=body)


async def _on_action_error(request: Request, exc: ActionError) -> JSONResponse:
    return JSONResponse(
        status_code=422, content={"error": str(exc), "detail": {"got": _brief(exc.got), "valid": list(exc.valid)}}
    )


async def _on_image_error(request: Request, exc: ImageError) -> JSONResponse:
    return JSONResponse(status_code=422, content={"error": str(exc)})


async def _on_http_exception(request: Request, exc: StarletteHTTPException) -> Response:
    headers = getattr(exc, "headers", None)
    if exc.status_code in (204, 304):
        return Response(status_code=exc.status_code, headers=headers)
    return JSONResponse(status_code=exc.status_code, content={"error": str(exc.detail)}, headers=headers)


# --- OpenAPI: the real error bodies ----------------------------------------


_REF = "#/components/schemas/"
_HTTP_METHODS = frozenset({"get", "put", "post", "delete", "options", "head", "patch", "trace"})
# Why every route may answer these (the middleware and the shared handlers), by status.
ERROR_DESCRIPTIONS = {
    "400": "the body could not be read as JSON text (e.g. it is not UTF-8)",
    "401": "missing or wrong bearer token (this server has one): send 'Authorization: Bearer <token>'",
    "404": "no such resource (unknown id, or its record expired)",
    "413": "request body larger than the server's max_body_bytes",
    "422": "invalid request: a malformed one lists each wrong field ({field, message, got}); one the service "
    "cannot take says why (error, and detail such as {got, valid})",
    "500": "unexpected error: {\"error\": \"internal error\", \"request_id\": ...}; the traceback is logged "
    "under that request id",
    "503": "cannot serve this now (no model loaded, queue full, store unreachable): retry after Retry-After seconds",
}
RETRY_AFTER_HEADER = {
    "description": "seconds to wait before retrying",
    "required": True,
    "schema": {"type": "string", "pattern": "^[0-9]+$"},
}


def _model_schemas(*models: type[ResponseModel]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for model in models:
        schema = model.model_json_schema(ref_template=_REF + "{model}", mode="serialization")
        out.update(schema.pop("$defs", {}))
        out[model.__name__] = schema
    return out


def _json_schema(response: Mapping[str, Any]) -> Any:
    return (response.get("content") or {}).get("application/json", {}).get("schema")


def document_errors(schema: dict[str, Any], *, token: bool = False) -> dict[str, Any]:
    """``schema`` (an OpenAPI document built by FastAPI) with our real error bodies
    on every operation, changed in place and returned.

    * 422: :class:`ValidationErrorResponse` or :class:`~services.common.schemas.ErrorResponse`
      (replacing FastAPI's ``HTTPValidationError``, which no route answers);
    * 400 on routes with a body (FastAPI's answer to one it cannot decode); 413 and 500 on
      every route; 503 (with ``Retry-After``) on every route but the probes (``/readyz``
      answers its own 503 body); 404 on routes with a path parameter; 401 on the routes
      behind the token when ``token``;
    * every other 4xx/5xx a route declares without a body schema: ``ErrorResponse``.
    """
    components = schema.setdefault("components", {}).setdefault("schemas", {})
    components.update(_model_schemas(ErrorResponse, ValidationErrorResponse, ReadinessResponse))
    error = {"$ref": _REF + "ErrorResponse"}
    invalid = {"anyOf": [{"$ref": _REF + "ValidationErrorResponse"}, error]}
    replaceable = (None, {}, {"$ref": _REF + "HTTPValidationError"}, error)
    for path, item in schema.get("paths", {}).items():
        for method, operation in item.items():
            if method not in _HTTP_METHODS:
                continue
            responses = operation.setdefault("responses", {})
            params = operation.get("parameters", [])
            wanted = {"413", "500"}
            if params or "requestBody" in operation:
                wanted.add("422")
            if "requestBody" in operation:
                wanted.add("400")  # FastAPI's answer to a body it cannot decode, before any validation
            if any(p.get("in") == "path" for p in params):
                wanted.add("404")
            if path not in PUBLIC_PATHS:
                wanted.add("503")
                if token:
                    wanted.add("401")
            fastapi_422 = responses.get("422", {})
            if _json_schema(fastapi_422) == {"$ref": _REF + "HTTPValidationError"}:
                responses["422"] = {"description": ERROR_DESCRIPTIONS["422"]}  # FastAPI's default: ours instead
            for code in sorted(wanted):
                declared = responses.get(code)
                if declared is None:
                    responses[code] = {"description": ERROR_DESCRIPTIONS[code]}
                elif code in ("413", "422") and ERROR_DESCRIPTIONS[code] not in declared.get("description", ""):
                    # the middleware and the shared handlers answer these whatever the route says
                    declared["description"] = f"{declared.get('description') or ''}; or {ERROR_DESCRIPTIONS[code]}"
            for code, response in responses.items():
                if code[:1] not in ("4", "5"):
                    continue
                body = _json_schema(response)
                if code == "422" and body in replaceable:
                    response["content"] = {"application/json": {"schema": invalid}}
                elif body in (None, {}):
                    response["content"] = {"application/json": {"schema": error}}
                if code == "503" and _json_schema(response) == error:
                    response.setdefault("headers", {})["Retry-After"] = RETRY_AFTER_HEADER
    text = json.dumps(schema)
    for name in ("HTTPValidationError", "ValidationError"):  # FastAPI's, referenced by no route now
        if f'"{_REF}{name}"' not in text:
            components.pop(name, None)
            text = json.dumps(schema)
    return schema


# --- /docs and /redoc, offline ------------------------------------------------

DOCS_URL = "/docs"
REDOC_URL = "/redoc"
DOCS_ASSETS_URL = "/docs/assets"
# what the pages load, shipped in the fastapi-offline wheel (``fastapi_offline/static``)
DOCS_ASSETS = ("swagger-ui-bundle.js", "swagger-ui.css", "redoc.standalone.js", "favicon.png")


def docs_assets_dir() -> Path:
    """The directory of Swagger UI's and ReDoc's files in the installed ``fastapi_offline``
    package (read where it is installed, never copied)."""
    try:
        root = importlib.resources.files("fastapi_offline") / "static"
    except ModuleNotFoundError as exc:
        raise RuntimeError("the API docs pages need the package fastapi-offline (a dependency in pyproject.toml): "
                           "pip install 'fastapi-offline>=1.7'") from exc
    directory = Path(str(root))
    missing = [name for name in DOCS_ASSETS if not (directory / name).is_file()]
    if missing:
        raise RuntimeError(f"fastapi-offline at {directory} lacks {', '.join(missing)}; expected "
                           f"{', '.join(DOCS_ASSETS)} (reinstall it: pip install --force-reinstall "
                           "'fastapi-offline>=1.7')")
    return directory


def add_offline_docs(app: FastAPI) -> None:
    """``/docs`` (Swagger UI, with its ``/docs/oauth2-redirect``) and ``/redoc`` on
    ``app`` (made with ``docs_url=None, redoc_url=None``), their scripts and styles served
    from :data:`DOCS_ASSETS_URL`. The pages and the files are behind the token like any
    route but the probes."""
    app.mount(DOCS_ASSETS_URL, StaticFiles(directory=docs_assets_dir()), name="docs-assets")
    oauth2_redirect = f"{DOCS_URL}/oauth2-redirect"
    app.swagger_ui_oauth2_redirect_url = oauth2_redirect

    def url(request: Request, path: str) -> str:
        """``path`` under the root path the app is served at (e.g. behind a proxy)."""
        return str(request.scope.get("root_path", "")).rstrip("/") + path

    def asset(request: Request, name: str) -> str:
        return url(request, f"{DOCS_ASSETS_URL}/{name}")

    @app.get(DOCS_URL, include_in_schema=False)
    async def swagger_ui(request: Request) -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=url(request, app.openapi_url), title=f"{app.title} - Swagger UI",
            swagger_js_url=asset(request, "swagger-ui-bundle.js"), swagger_css_url=asset(request, "swagger-ui.css"),
            swagger_favicon_url=asset(request, "favicon.png"), oauth2_redirect_url=url(request, oauth2_redirect),
            init_oauth=app.swagger_ui_init_oauth, swagger_ui_parameters=app.swagger_ui_parameters)

    @app.get(oauth2_redirect, include_in_schema=False)
    async def swagger_ui_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    @app.get(REDOC_URL, include_in_schema=False)
    async def redoc(request: Request) -> HTMLResponse:
        return get_redoc_html(openapi_url=url(request, app.openapi_url), title=f"{app.title} - ReDoc",
                              redoc_js_url=asset(request, "redoc.standalone.js"),
                              redoc_favicon_url=asset(request, "favicon.png"), with_google_fonts=False)


# --- app factory ------------------------------------------------------------


def create_app(
    title: str,
    version: str,
    settings: ServiceSettings | None = None,
    ready_check: Callable[[], bool] | None = None,
    **fastapi_kwargs: Any,
) -> FastAPI:
    """A FastAPI app with /healthz, /readyz, /metrics, request ids, metrics and the
    shared error shapes.

    ``ready_check`` returns ``True`` when the service can serve (model loaded and
    warmed up); returning ``False`` or raising :class:`NotReady` (its message is
    the reason) answers /readyz with 503. ``None`` means always ready.
    ``fastapi_kwargs`` go to ``FastAPI(...)`` (e.g. ``lifespan``). ``/docs`` and
    ``/redoc`` are served offline (:func:`add_offline_docs`).
    """
    app = FastAPI(title=title, version=version, docs_url=None, redoc_url=None, **fastapi_kwargs)
    add_offline_docs(app)
    registry = CollectorRegistry(auto_describe=True)
    metrics = HttpMetrics(registry)
    app.state.settings = settings
    app.state.registry = registry
    app.state.http_metrics = metrics
    app.state.ready_check = ready_check

    app.add_middleware(RequestContextMiddleware, metrics=metrics, settings=settings)
    app.add_exception_handler(RequestValidationError, _on_validation_error)  # type: ignore[arg-type]
    app.add_exception_handler(ClientError, _on_client_error)  # type: ignore[arg-type]
    app.add_exception_handler(ActionError, _on_action_error)  # type: ignore[arg-type]
    app.add_exception_handler(ImageError, _on_image_error)  # type: ignore[arg-type]
    app.add_exception_handler(StarletteHTTPException, _on_http_exception)  # type: ignore[arg-type]

    # The probes never wait for a thread behind the routes' work: /healthz runs on the
    # event loop, /readyz and /metrics on a lane of their own (a check may do I/O).
    probes = ThreadLane("probes", PROBE_THREADS)
    app.state.probe_lane = probes

    def readiness() -> tuple[bool, str | None, bool]:
        check = app.state.ready_check
        try:
            if check is None or bool(check()):
                return True, None, False
            return False, "ready check returned false", False
        except NotReady as exc:
            return False, str(exc) or "not ready", exc.final
        except Exception as exc:  # a failing check means not ready, not a crash
            logger.warning("ready check failed", exc_info=True)
            return False, f"ready check failed: {type(exc).__name__}: {exc}", False

    @app.get("/healthz", tags=["probes"], summary="liveness")
    async def healthz() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/readyz", tags=["probes"], summary="readiness (503 until ready; \"final\": true when it never will be "
             "by itself)", response_model=None,
             responses={200: {"model": ReadinessResponse, "description": "ready"},
                        503: {"model": ReadinessResponse, "description": "not ready, and why"}})
    async def readyz() -> JSONResponse:
        ready, reason, final = await probes.run(readiness)
        if ready:
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "not ready", "reason": reason, "final": final}, status_code=503)

    @app.get("/metrics", tags=["probes"], summary="Prometheus metrics", response_class=Response,
             responses={200: {"description": "the Prometheus text format",
                              "content": {"text/plain": {"schema": {"type": "string"}}}}})
    async def metrics_endpoint() -> Response:
        return Response(await probes.run(generate_latest, registry), media_type=CONTENT_TYPE_LATEST)

    build_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        """FastAPI's document, with our error bodies (:func:`document_errors`); built once."""
        if app.openapi_schema is None:
            token = getattr(app.state.settings, "auth_token", None) is not None
            app.openapi_schema = document_errors(build_openapi(), token=token)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


# --- logging ----------------------------------------------------------------

_STD_RECORD_KEYS = frozenset(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {
    "message",
    "asctime",
    "taskName",
    "color_message",  # uvicorn's ANSI-coloured copy of the message
}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: ts, level, logger, message, request_id, extras, exc."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 6),
            "level": record.levelname.lower(),
            "logger": record.name,
            "message": record.getMessage(),
        }
        rid = getattr(record, "request_id", None) or _request_id.get()
        if rid:
            out["request_id"] = rid
        for key, value in record.__dict__.items():
            if key not in _STD_RECORD_KEYS and key not in out and not key.startswith("_"):
                out[key] = value
        if record.exc_info:
            out["exc"] = "".join(traceback.format_exception(*record.exc_info))
        return json.dumps(out, default=str)


def configure_logging(
    level: str | int = "info", stream: TextIO | None = None, json_lines: bool = True
) -> logging.Handler:
    """Send all logs (uvicorn's too) as JSON lines to ``stream`` (stderr by default).

    Idempotent: calling it again replaces the handler it installed before.
    """
    root = logging.getLogger()
    for handler in list(root.handlers):
        if getattr(handler, "_reflectvlm", False):
            root.removeHandler(handler)
    handler = logging.StreamHandler(stream or sys.stderr)
    handler._reflectvlm = True  # type: ignore[attr-defined]
    handler.setFormatter(
        JsonFormatter() if json_lines else logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s")
    )
    root.addHandler(handler)
    root.setLevel(level.upper() if isinstance(level, str) else level)
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers.clear()
        lg.propagate = True
    return handler


# --- server -----------------------------------------------------------------


def run_server(app: FastAPI | str, settings: ServiceSettings, **uvicorn_kwargs: Any) -> None:
    """Serve ``app`` with uvicorn on ``settings.host:settings.port``.

    More than one worker needs an import string (``"pkg.module:app"`` or, with
    ``factory=True``, a factory), because uvicorn re-imports the app in each worker.
    """
    import uvicorn

    if settings.workers > 1 and not isinstance(app, str):
        raise ValueError(
            f"workers={settings.workers} needs the app as an import string like 'services.sim_worker.app:create_app' "
            "(with factory=True), not an app object"
        )
    configure_logging(settings.log_level)
    options: dict[str, Any] = {
        "host": settings.host,
        "port": settings.port,
        "log_level": settings.log_level,
        "log_config": None,
        "access_log": False,
        "workers": settings.workers if isinstance(app, str) else None,
    }
    options.update(uvicorn_kwargs)
    uvicorn.run(app, **options)


__all__ = [
    "PUBLIC_PATHS",
    "REQUEST_ID_HEADER",
    "ClientError",
    "HttpMetrics",
    "JsonFormatter",
    "NotReady",
    "PROBE_THREADS",
    "ReadinessResponse",
    "RequestContextMiddleware",
    "ThreadLane",
    "ValidationErrorResponse",
    "add_offline_docs",
    "configure_logging",
    "create_app",
    "docs_assets_dir",
    "document_errors",
    "get_request_id",
    "json_safe",
    "run_server",
    "validation_detail",
]
