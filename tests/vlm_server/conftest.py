"""Fixtures the vlm_server tests share."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fixtures import TINY_CONCEPTS, save_tiny_vlm


@pytest.fixture(scope="session")
def collected_boards(tmp_path_factory) -> Path:
    """Expert episodes of boards 3 and 4 at 112 px (``data``; with ``--held-out-from 4``
    board 3 trains and board 4 is held out) and an untrained board-concepts checkpoint
    (``concepts``): what the tests of the readers trained on collected frames read.
    Read only: a test writes what it makes under its own tmp_path."""
    from orchestrator.cli import main

    root = tmp_path_factory.mktemp("collected_boards")
    assert main(["collect", "--tasks", "seeds:3-4", "--inits", "1", "--image-size", "112", "--workers", "1",
                 "--quiet", "--out", str(root / "data")]) == 0
    save_tiny_vlm(root / "concepts", "test", spec=TINY_CONCEPTS)
    return root
