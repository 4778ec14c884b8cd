"""Fixtures of the orchestrator tests: a tiny VLM checkpoint and dynamics pipeline, a Redis namespace."""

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


@pytest.fixture(scope="module")
def dynamics_checkpoint(tmp_path_factory):
    """A tiny untrained dynamics pipeline (2 denoising steps): enough to imagine."""
    from tests.fixtures import tiny_dynamics

    path = tmp_path_factory.mktemp("dyn") / "tiny"
    tiny_dynamics(0, steps=2).save(path)
    return path
