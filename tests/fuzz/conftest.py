"""The property-based API suite: schemathesis over each service's own OpenAPI document.

Each service's app runs in process (schemathesis' ASGI transport, lifespan included)
with its real parts: the MuJoCo simulator, the tiny VLM and dynamics checkpoints, the
orchestrator on the real Redis. Every generated request must answer without a 5xx and
as its operation documents it (status code, content type, headers, body schema).

Seeded and bounded: hypothesis draws from ``REFLECTVLM_FUZZ_SEED`` (default 20: the
same seed sends the same requests) with no example database, at most ``MAX_EXAMPLES``
fuzzed requests per operation (each module sets its own; times
``REFLECTVLM_FUZZ_SCALE``, default 1), plus schemathesis' coverage cases. The requests
each service got (status codes, server errors, schema violations) are printed at the end
of the run, and written as JSON to ``REFLECTVLM_FUZZ_REPORT`` when that is set.

    REFLECTVLM_FUZZ_REPORT=fuzz.json .venv/bin/python -m pytest tests/fuzz -q
"""

from __future__ import annotations

import json
import os
from typing import Any

import pytest

from tests.fuzz.support import FUZZ_LOG, FUZZ_SCALE, FUZZ_SEED, FuzzLog


def pytest_configure(config: pytest.Config) -> None:
    config.stash[FUZZ_LOG] = FuzzLog()


@pytest.fixture(autouse=True)
def subnormal_floats():
    """Hypothesis refuses to draw floats while the CPU flushes denormals to zero, which
    the model servers turn on when they start (for speed; services/common/model_app.py)
    and earlier tests in the same process may have left on: off while a case is drawn."""
    import torch

    torch.set_flush_denormal(False)
    yield


@pytest.hookimpl(tryfirst=True)
def pytest_runtest_setup(item: pytest.Item) -> None:
    # schemathesis 4.32.5 reads and writes ``item._nodeid`` to name each operation's
    # subtest; pytest 9.2 keeps the id elsewhere. A plain attribute lets it run (the
    # operation still names each subtest in the report).
    if not hasattr(item, "_nodeid"):
        item._nodeid = item.nodeid  # type: ignore[attr-defined]


@pytest.fixture(scope="session")
def fuzz_log(request: pytest.FixtureRequest) -> FuzzLog:
    return request.config.stash[FUZZ_LOG]


def pytest_terminal_summary(terminalreporter: Any, exitstatus: int, config: pytest.Config) -> None:
    log = config.stash.get(FUZZ_LOG, None)
    if log is None or not log.services:
        return
    terminalreporter.section("API fuzz (schemathesis)")
    for name, tally in log.services.items():
        statuses = ", ".join(f"{code}: {n}" for code, n in sorted(tally.statuses.items()))
        busy = " (a 503 is the documented full queue, not a server error)" if tally.busy_503 else ""
        terminalreporter.write_line(
            f"{name}: {tally.requests} generated requests in {tally.seconds:.0f} s, {tally.server_errors} server "
            f"errors, {tally.violations} schema violations (statuses {statuses}){busy}")
    total = sum(t.requests for t in log.services.values())
    terminalreporter.write_line(f"total: {total} requests, seed {FUZZ_SEED}, scale {FUZZ_SCALE:g}")
    path = os.environ.get("REFLECTVLM_FUZZ_REPORT")
    if path:
        report = {"seed": FUZZ_SEED, "scale": FUZZ_SCALE,
                  "services": {name: t.as_json() for name, t in log.services.items()}}
        with open(path, "w") as fh:
            json.dump(report, fh, indent=2)


