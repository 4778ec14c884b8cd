"""Fixtures shared by the whole test tree."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from tests.helpers import serve_app


@pytest.fixture
def live_server() -> Iterator[Callable[..., str]]:
    """Start ASGI apps under real uvicorn on loopback: ``base_url = live_server(app)``.

    Every server started through the fixture stops at the end of the test.
    """
    with contextlib.ExitStack() as stack:

        def start(app: Any, **config: Any) -> str:
            return stack.enter_context(serve_app(app, **config))

        yield start
