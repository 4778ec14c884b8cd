"""The transport under every client: JSON over HTTP to one of several replicas.

:class:`JsonClient` sends each call to the next base URL (round robin) with the bearer
token, retries connection errors and "try again" statuses (429, 502, 503, 504) with
exponential backoff on the next replica, honouring ``Retry-After``, and raises
:class:`ServiceError` for everything else. It only transports: what a call means is in
:mod:`reflectvlm_client.clients`.
"""

from __future__ import annotations

import email.utils
import itertools
import threading
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from typing import Any, Protocol, Self, TypeVar

import httpx
from pydantic import BaseModel

R = TypeVar("R", bound=BaseModel)

RETRY_STATUSES = frozenset({429, 502, 503, 504})  # "try again later": nothing was done, another replica may serve
MAX_RETRY_AFTER_S = 30.0  # a longer Retry-After is cut to this
# Errors after which another attempt may succeed: the connection failed or dropped.
RETRY_ERRORS = (httpx.ConnectError, httpx.ConnectTimeout, httpx.RemoteProtocolError, httpx.ReadError,
                httpx.WriteError)


class ServiceError(RuntimeError):
    """A service answered with an error, or could not be reached after retries.

    ``status``: the HTTP status (``None`` when no answer came); ``outcome``: ``refused``
    (an error answer), ``timeout`` or ``unavailable`` (gave up after retries);
    ``detail``: the answer's JSON body (``{"error": ..., "detail": ...}``), when it had one."""

    def __init__(self, message: str, status: int | None = None, outcome: str = "refused", *,
                 detail: Any = None, url: str | None = None):
        super().__init__(message)
        self.status = status
        self.outcome = outcome
        self.detail = detail
        self.url = url


class CallObserver(Protocol):
    """What a client reports of its calls (e.g. to Prometheus): each call's seconds,
    retries and backoff included, by service, route and outcome (``ok``, ``refused``,
    ``timeout``, ``unavailable``), and each retry."""

    def observe(self, service: str, path: str, outcome: str, seconds: float) -> None: ...

    def retried(self, service: str, path: str) -> None: ...


def bearer_headers(token: str | None) -> dict[str, str]:
    """The ``Authorization`` header a token-protected service wants (none without a token)."""
    return {"Authorization": f"Bearer {token}"} if token else {}


def retry_after(response: httpx.Response, most: float = MAX_RETRY_AFTER_S) -> float:
    """The seconds a ``Retry-After`` header asks for (a number or an HTTP date), 0 to ``most``; 0 without one."""
    value = response.headers.get("Retry-After", "").strip()
    if not value:
        return 0.0
    try:
        seconds = float(value)
    except ValueError:
        try:
            seconds = email.utils.parsedate_to_datetime(value).timestamp() - time.time()
        except (TypeError, ValueError):
            return 0.0
    return min(most, max(0.0, seconds))


def _json_or_none(response: httpx.Response) -> Any:
    try:
        return response.json()
    except ValueError:  # not JSON (nor UTF-8)
        return None


class Closing:
    """``with client:`` closes the client at the end of the block."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class JsonClient(Closing):
    """Calls one of several replicas (round robin), retrying connection errors and
    ``retry_statuses`` with exponential backoff (``backoff * 2**attempt`` seconds, or
    the answer's ``Retry-After`` when longer, at most ``max_retry_after``) on the next
    replica; a timeout is not retried (the call may still be running there).

    ``token``: the bearer token of every call. ``headers``: a function giving headers
    for each call (e.g. a request id). ``service`` names the role for ``metrics``
    (a :class:`CallObserver`). Thread-safe: one client may serve many threads."""

    def __init__(
        self,
        base_urls: str | Sequence[str],
        timeout: float = 60.0,
        retries: int = 4,
        backoff: float = 0.2,
        token: str | None = None,
        service: str = "service",
        metrics: CallObserver | None = None,
        headers: Callable[[], Mapping[str, str]] | None = None,
        retry_statuses: Collection[int] = RETRY_STATUSES,
        max_retry_after: float = MAX_RETRY_AFTER_S,
        transport: httpx.BaseTransport | None = None,
    ):
        urls = [base_urls] if isinstance(base_urls, str) else list(base_urls)
        if not urls:
            raise ValueError("expected at least one service URL, got none")
        if retries < 0:
            raise ValueError(f"retries must be >= 0, got {retries}")
        self.base_urls = [u.rstrip("/") for u in urls]
        self.retries = retries
        self.backoff = backoff
        self.service = service
        self.metrics = metrics
        self.retry_statuses = frozenset(retry_statuses)
        self.max_retry_after = max_retry_after
        self._headers = headers
        self._http = httpx.Client(timeout=timeout, headers=bearer_headers(token), transport=transport)
        self._next = itertools.cycle(range(len(self.base_urls)))
        self._lock = threading.Lock()

    def _pick(self) -> str:
        with self._lock:
            return self.base_urls[next(self._next)]

    # --- calls ----------------------------------------------------------------

    def post(self, path: str, body: Any, response_model: type[R], *, route: str | None = None) -> R:
        """POST ``body`` (JSON) to ``path``; the answer parsed as ``response_model``."""
        resp = self.request("POST", path, json=body, route=route)
        return response_model.model_validate_json(resp.content)

    def get(self, path: str, response_model: type[R], *, params: Mapping[str, Any] | None = None,
            route: str | None = None) -> R:
        """GET ``path``; the answer parsed as ``response_model``."""
        resp = self.request("GET", path, params=params, route=route)
        return response_model.model_validate_json(resp.content)

    def request(self, method: str, path: str, *, json: Any = None, params: Mapping[str, Any] | None = None,
                route: str | None = None, accept: Collection[int] = (), retries: int | None = None
                ) -> httpx.Response:
        """One call, retried as the class says; the answer when its status is below 400 or
        in ``accept``, else a :class:`ServiceError`. ``route`` (default ``path``) labels
        the call for ``metrics``: a template such as ``/v1/episodes/{id}``."""
        label = route or path
        if self.metrics is None:
            return self._request(method, path, json, params, label, accept, retries)
        started = time.perf_counter()
        outcome = "ok"
        try:
            return self._request(method, path, json, params, label, accept, retries)
        except ServiceError as exc:
            outcome = exc.outcome
            raise
        finally:
            self.metrics.observe(self.service, label, outcome, time.perf_counter() - started)

    def _request(self, method: str, path: str, body: Any, params: Mapping[str, Any] | None, label: str,
                 accept: Collection[int], retries: int | None) -> httpx.Response:
        retries = self.retries if retries is None else retries
        headers = dict(self._headers()) if self._headers is not None else {}
        last, last_status = "no attempt", None
        for attempt in range(retries + 1):
            url = self._pick() + path
            delay = self.backoff * 2**attempt
            try:
                resp = self._http.request(method, url, json=body, params=params, headers=headers)
            except RETRY_ERRORS as exc:
                last, last_status = f"{url}: {type(exc).__name__}: {exc}", None
            except httpx.TimeoutException as exc:
                raise ServiceError(f"{url} timed out: {exc}", outcome="timeout", url=url) from exc
            else:
                if resp.status_code < 400 or resp.status_code in accept:
                    return resp
                if resp.status_code not in self.retry_statuses:
                    raise ServiceError(f"{url} answered {resp.status_code}: {resp.text[:500]}", resp.status_code,
                                       detail=_json_or_none(resp), url=url)
                last, last_status = f"{url}: {resp.status_code} {resp.text[:200]}", resp.status_code
                delay = max(delay, retry_after(resp, self.max_retry_after))
            if attempt < retries:
                if self.metrics is not None:
                    self.metrics.retried(self.service, label)
                time.sleep(delay)
        raise ServiceError(f"gave up after {retries + 1} attempts: {last}", last_status, outcome="unavailable")

    def close(self) -> None:
        self._http.close()


__all__ = ["MAX_RETRY_AFTER_S", "RETRY_STATUSES", "CallObserver", "Closing", "JsonClient", "ServiceError",
           "bearer_headers", "retry_after"]
