"""Fixtures of the DAgger tests (test_dagger.py, test_worker.py)."""

from __future__ import annotations

import pytest

from tests.orchestrator.dagger_helpers import cleanup_redis, tiny_checkpoint, token


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    import torch

    torch.set_num_threads(1)
    return tiny_checkpoint(tmp_path_factory.mktemp("vlm") / "tiny")


@pytest.fixture
def tok():
    value = token()
    yield value
    cleanup_redis(value)
