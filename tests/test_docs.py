"""The docs stay true to the code and the tree: docs/configuration.md is what the
settings classes give, the README's links and its Layout block name files that exist."""

from __future__ import annotations

import importlib.util
import re
import sys
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
CONFIGURATION = REPO / "docs" / "configuration.md"
REGENERATE = "python scripts/configuration_doc.py"


def _load_script() -> ModuleType:
    name = "configuration_doc"
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, REPO / "scripts" / "configuration_doc.py")
    assert spec and spec.loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def script() -> ModuleType:
    return _load_script()


def documented_settings_vars() -> dict[str, str]:
    """``{ENV_VAR: class name}`` for every field of the six settings classes."""
    from orchestrator.settings import OrchestratorSettings, WorkerSettings, ZeroShotSettings
    from services.common.settings import DynamicsServerSettings, SimWorkerSettings, VLMServerSettings, env_vars

    classes = (SimWorkerSettings, VLMServerSettings, DynamicsServerSettings, OrchestratorSettings, WorkerSettings,
               ZeroShotSettings)
    return {var: cls.__name__ for cls in classes for var in env_vars(cls)}


def test_configuration_doc_is_generated(script: ModuleType) -> None:
    expected = script.render()
    current = CONFIGURATION.read_text() if CONFIGURATION.exists() else ""
    assert current == expected, (f"docs/configuration.md is out of date with the settings classes: "
                                 f"run `{REGENERATE}`")


def test_configuration_doc_check_flag(script: ModuleType, capsys: pytest.CaptureFixture[str]) -> None:
    assert script.main(["--check"]) == (0 if CONFIGURATION.read_text() == script.render() else 1)
    original = script.OUTPUT
    try:
        script.OUTPUT = original.with_name("configuration.missing.md")  # a file that is not there differs
        assert script.main(["--check"]) == 1
    finally:
        script.OUTPUT = original
    assert REGENERATE in capsys.readouterr().err


def test_configuration_doc_lists_every_env_var() -> None:
    text = CONFIGURATION.read_text()
    documented = set(re.findall(r"`(REFLECTVLM_[A-Z0-9_]+)`", text))
    missing = sorted(var for var in documented_settings_vars() if var not in documented)
    assert not missing, f"docs/configuration.md lacks {missing}: run `{REGENERATE}`"


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation but - and _ dropped, spaces as -."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    anchors: set[str] = set()
    seen: dict[str, int] = {}
    inside = False
    for line in path.read_text().splitlines():
        if line.startswith("```"):
            inside = not inside
        if inside or not (m := re.match(r"#{1,6} (.*)", line)):
            continue
        slug = _slug(m.group(1))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        anchors.add(slug if n == 0 else f"{slug}-{n}")
    return anchors


def _readme_links() -> list[str]:
    text = re.sub(r"```.*?```", "", README.read_text(), flags=re.S)  # links in code blocks are not links
    return re.findall(r"\]\(([^)\s]+)\)", text)


def test_readme_links_point_to_files_that_exist() -> None:
    links = [link for link in _readme_links() if not re.match(r"[a-z][a-z0-9+.-]*:", link)]  # not http:, mailto:
    assert links, "README.md has no relative links (the parsing is off)"
    broken = []
    for link in links:
        path, _, anchor = link.partition("#")
        target = (README.parent / path).resolve() if path else README
        if not target.exists():
            broken.append(f"{link}: no file {target.relative_to(REPO) if target.is_relative_to(REPO) else target}")
        elif anchor and target.suffix == ".md" and anchor not in _anchors(target):
            broken.append(f"{link}: {target.relative_to(REPO)} has no heading with anchor #{anchor}")
    assert not broken, "README.md links to what is not there:\n" + "\n".join(broken)


_PATH = re.compile(r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*/?$")


def _is_path(token: str) -> bool:
    return bool(_PATH.match(token)) and ("/" in token or bool(re.search(r"\.[A-Za-z0-9]+$", token)))


def layout_paths() -> list[tuple[str, list[str]]]:
    """(line, the paths it names) for each line of the code block under "## Layout": its
    first token, and after it, on a line of several directories, each further column (two or
    more spaces apart) that is one path; the rest of the line is description."""
    text = README.read_text()
    assert "\n## Layout\n" in text, "README.md has no '## Layout' section"
    section = text.split("\n## Layout\n", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```[^\n]*\n(.*?)```", section, flags=re.S)
    assert block, "README.md's Layout section has no code block"
    out = []
    for line in block.group(1).splitlines():
        if not line.strip():
            continue
        first, _, rest = line.strip().partition(" ")
        if not _is_path(first):
            out.append((line, []))
            continue
        paths = [first]
        for column in re.split(r"\s{2,}", rest.strip()):
            if " " in column or not _is_path(column):
                break
            paths.append(column)
        out.append((line, paths))
    return out


def test_readme_layout_lists_paths_that_exist() -> None:
    lines = layout_paths()
    assert len(lines) >= 5, "README.md's Layout block is nearly empty (the parsing is off)"
    problems = []
    for line, paths in lines:
        if not paths:
            problems.append(f"not a path first: {line.strip()!r}")
        for path in paths:
            target = REPO / path
            if not target.exists() or (path.endswith("/") and not target.is_dir()):
                problems.append(f"{path}: not in the tree")
    assert not problems, "README.md's Layout block:\n" + "\n".join(problems)
