"""Helpers of the API fuzz suite (see conftest.py): its schemathesis configuration,
the request tally, the in-process apps and realistic-input hooks."""

from __future__ import annotations

import contextlib
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

import schemathesis  # noqa: E402
from schemathesis.checks import (  # noqa: E402
    content_type_conformance,
    not_a_server_error,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.python import asgi  # noqa: E402

FUZZ_SEED = int(os.environ.get("REFLECTVLM_FUZZ_SEED", "20"))
FUZZ_SCALE = float(os.environ.get("REFLECTVLM_FUZZ_SCALE", "1"))
# What a response must pass: no 5xx, and exactly what the operation documents.
CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
]


def fuzz_config(max_examples: int, busy_503: bool = False) -> schemathesis.Config:
    """Seeded (the same seed draws the same requests; hypothesis is not derandomized, so
    that the seed picks them), no example database (a run does not depend on the last
    one), valid and invalid inputs, no stateful phase (each test is one request).

    ``busy_503``: a 503 is not a server error (a service whose bounded queue the
    suite fills on purpose answers it; it must still be documented, Retry-After included)."""
    allowed = ["2xx", "3xx", "4xx", *(["503"] if busy_503 else [])]
    return schemathesis.Config.from_dict({
        "seed": FUZZ_SEED,
        "suppress-health-check": ["all"],
        "generation": {
            "mode": "all",
            "max-examples": max(1, round(max_examples * FUZZ_SCALE)),
            "database": "none",
        },
        "checks": {"not_a_server_error": {"expected-statuses": allowed}},
        "phases": {"stateful": {"enabled": False}},
    })


@dataclass
class ServiceTally:
    requests: int = 0
    statuses: Counter = field(default_factory=Counter)
    by_operation: Counter = field(default_factory=Counter)
    by_phase: Counter = field(default_factory=Counter)
    busy_503: bool = False  # a 503 (queue full, documented) is not a server error here
    server_errors: int = 0
    violations: int = 0
    seconds: float = 0.0

    def as_json(self) -> dict[str, Any]:
        return {"requests": self.requests, "server_errors": self.server_errors, "violations": self.violations,
                "seconds": round(self.seconds, 1), "statuses": dict(sorted(self.statuses.items())),
"by_phase": dict(sorted(self.by_phase.items())),
                "by_operation": dict(sorted(self.by_operation.items()))}


class FuzzLog:
    """The requests each service got, with their status codes, server errors and
    responses that did not match the documents."""

    def __init__(self) -> None:
        self.services: dict[str, ServiceTally] = {}

    def tally(self, service: str) -> ServiceTally:
        return self.services.setdefault(service, ServiceTally())

    def call_and_validate(self, service: str, case: schemathesis.Case, **kwargs: Any) -> Any:
        """Send ``case``, count it, and run :data:`CHECKS` on the answer."""
        __tracebackhide__ = True
        tally = self.tally(service)
        response = case.call(**kwargs)
        tally.requests += 1
        tally.statuses[response.status_code] += 1
        tally.by_operation[f"{case.operation.label} -> {response.status_code}"] += 1
        if case.meta is not None:
            tally.by_phase[f"{case.meta.phase.name.value} {case.meta.generation.mode.value}"] += 1
        server_error = response.status_code >= 500 and not (tally.busy_503 and response.status_code == 503)
        tally.server_errors += server_error
        try:
            case.validate_response(response, checks=CHECKS)
        except Exception:
            tally.violations += not server_error
            raise
        return response


FUZZ_LOG = pytest.StashKey[FuzzLog]()  # the session's tally, on the pytest config


def wait_ready(app: Any, timeout: float = 120.0) -> None:
    """Poll the app's ``/readyz`` (in process) until it answers 200."""
    deadline = time.monotonic() + timeout
    with asgi.get_client(app) as client:  # starts the app's lifespan (it runs until asgi_schema ends)
        while True:
            resp = client.get("/readyz")
            if resp.status_code == 200:
                return
            if time.monotonic() > deadline or resp.json().get("final"):
                raise RuntimeError(f"the app did not become ready within {timeout:.0f} s: {resp.text}")
            time.sleep(0.05)


@contextlib.contextmanager
def asgi_schema(app: Any, service: str, log: FuzzLog, max_examples: int, busy_503: bool = False,
                token: str | None = None) -> Iterator[schemathesis.BaseSchema]:
    """The app's OpenAPI document, loaded from the app (with ``token`` when it needs one;
    the generated requests go without), with the app started and ready; the app's
    lifespan stops (and the time spent is counted) when the block ends."""
    started = time.monotonic()
    log.tally(service).busy_503 = busy_503
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    schema = schemathesis.openapi.from_asgi("/openapi.json", app, config=fuzz_config(max_examples, busy_503),
                                            headers=headers)
    try:
        wait_ready(app)
        yield schema
    finally:
        asgi.shutdown_lifespans()
        log.tally(service).seconds += time.monotonic() - started


def realistic(strategy_for: Callable[[str, dict[str, Any]], Any], part: str = "body") -> Callable[[Any, Any], Any]:
    """A schema hook (``flatmap_body``, or ``flatmap_path_parameters`` for ``part=
    "path_parameters"``): the generated dict of the operation at ``path`` is drawn as
    generated or from ``strategy_for(path, generated)`` (e.g. with a real state token
    or image in place of the generated one); ``None`` keeps what was generated.

    The realistic branch comes first: hypothesis draws the first branch of a
    ``one_of`` more often, and about half of the examples then reach the logic behind
    the validation."""
    from hypothesis import strategies as st

    def flatmap(context: Any, generated: Any) -> Any:
        real = strategy_for(context.operation.path, generated) if isinstance(generated, dict) else None
        return st.just(generated) if real is None else st.one_of(real, st.just(generated))

    flatmap.__name__ = f"flatmap_{part}"
    return flatmap


RELOAD_TOO_LONG_BODY = {"checkpoint": "x" * 256}  # one path component over NAME_MAX (255 bytes)
