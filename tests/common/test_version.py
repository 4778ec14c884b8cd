from __future__ import annotations

import tomllib
from importlib import metadata
from pathlib import Path

import services.common
from services.common.version import DISTRIBUTION, UNKNOWN_VERSION, VERSION, installed_version

PYPROJECT = Path(__file__).resolve().parents[2] / "pyproject.toml"


def test_version_is_the_installed_distributions() -> None:
    assert VERSION == metadata.version(DISTRIBUTION)
    assert services.common.VERSION == VERSION


def test_distribution_is_the_project_in_pyproject() -> None:
    project = tomllib.loads(PYPROJECT.read_text())["project"]
    assert DISTRIBUTION == project["name"]


def test_a_distribution_that_is_not_installed_has_the_unknown_version() -> None:
    assert installed_version("reflectvlm-no-such-distribution") == UNKNOWN_VERSION
