"""The client package (``clients/python``) stands alone and is the one home of the wire
models: it installs into a fresh virtual environment that holds nothing but it, httpx
and pydantic (offline: the wheel is built here, the two are linked from this
environment), and talks to a real sim worker from there; the project's schemas are the
package's own classes, with the server-side checks installed."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import tomllib
from importlib import metadata
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import reflectvlm_client  # noqa: E402
from reflectvlm_client import schemas as wire  # noqa: E402

from services.common import schemas  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
PACKAGE = REPO / "clients" / "python"
ALONE_SCRIPT = textwrap.dedent('''
    import importlib.util, json, sys
    import reflectvlm_client as rc

    hidden = [m for m in ("services", "orchestrator", "fastapi", "numpy", "torch", "PIL", "prometheus_client")
              if importlib.util.find_spec(m) is not None]
    # standing alone, the palette and the generator versions are the server's to judge
    rc.ProposeRequest(goal_image=rc.ImagePayload(data="", width=1, height=1),
                      image=rc.ImagePayload(data="", width=1, height=1), colors=["Teal", "red"])
    refused = []
    for bad in ({"colors": ["red", "RED"]}, {"generator_version": 0}):
        try:
            if "colors" in bad:
                rc.check_colors(bad["colors"])
            else:
                rc.TaskSpec(seed=0, **bad)
        except ValueError as exc:
            refused.append(str(exc))
    with rc.SimWorkerClient(sys.argv[1], retries=0) as sim:
        described = sim.describe(rc.TaskSpec(seed=3))
        try:
            sim.describe(rc.TaskSpec(seed=3, generator_version=7))
            status = None
        except rc.ServiceError as exc:
            status = exc.status
    print(json.dumps({"file": rc.__file__, "version": rc.__version__, "hidden": hidden, "refused": refused,
                      "described": described.model_dump(mode="json"), "status": status}))
''')


def _closure(names: list[str]) -> list[metadata.Distribution]:
    """The installed distributions ``names`` need to import (extras and unmet markers left out)."""
    found: dict[str, metadata.Distribution] = {}
    todo = list(names)
    while todo:
        name = todo.pop()
        key = re.sub(r"[-_.]+", "-", name).lower()
        if key in found:
            continue
        found[key] = dist = metadata.distribution(name)
        for requirement in dist.requires or []:
            spec, _, marker = requirement.partition(";")
            if "extra" in marker:
                continue
            dep = re.match(r"[A-Za-z0-9._-]+", spec.strip()).group(0)
            try:
                metadata.distribution(dep)
            except metadata.PackageNotFoundError:
                if marker.strip():  # e.g. a backport this Python does not need
                    continue
                raise
            todo.append(dep)
    return list(found.values())


def _link_distributions(dists: list[metadata.Distribution], target: Path) -> None:
    """Symlink each distribution's top-level packages and metadata into ``target``."""
    target.mkdir()
    for dist in dists:
        site = Path(dist.locate_file(""))
        for top in sorted({Path(f).parts[0] for f in dist.files or [] if not str(f).startswith("..")}):
            if top != "__pycache__" and not (target / top).exists():
                (target / top).symlink_to(site / top)


def test_the_package_installs_alone_and_talks_to_a_sim_worker(live_server, tmp_path) -> None:
    from services.common.settings import SimWorkerSettings
    from services.sim_worker.app import create_sim_app
    from services.sim_worker.simulator import Simulator

    source = tmp_path / "source"  # a copy: building writes build/ and *.egg-info beside the sources
    shutil.copytree(PACKAGE, source, ignore=shutil.ignore_patterns("*.egg-info", "build", "__pycache__", "tests"))
    venv, wheels = tmp_path / "venv", tmp_path / "wheels"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True)
    python = venv / "bin" / "python"
    pip = [sys.executable, "-m", "pip", "--disable-pip-version-check", "-q"]
    subprocess.run([*pip, "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-w", str(wheels), str(source)],
                   check=True)
    wheel = next(wheels.glob("reflectvlm_client-*.whl"))
    subprocess.run([*pip, "--python", str(python), "install", "--no-deps", "--no-index", str(wheel)], check=True)
    site = Path(subprocess.run([str(python), "-I", "-c", "import sysconfig; print(sysconfig.get_path('purelib'))"],
                               check=True, capture_output=True, text=True).stdout.strip())
    _link_distributions(_closure(["httpx", "pydantic"]), tmp_path / "deps")
    (site / "deps.pth").write_text(f"{tmp_path / 'deps'}\n")

    url = live_server(create_sim_app(SimWorkerSettings(port=0), simulator=Simulator(cache_size=1)))
    run = subprocess.run([str(python), "-I", "-c", ALONE_SCRIPT, url], capture_output=True, text=True, timeout=120,
                         cwd=tmp_path)
    assert run.returncode == 0, run.stderr
    out = json.loads(run.stdout)
    assert out["file"].startswith(str(site)) and out["version"] == _package_version()
    assert out["hidden"] == [], f"the fresh environment sees {out['hidden']}"
    assert "duplicate colour(s) 'red'" in out["refused"][0] and "versions start at 1" in out["refused"][1]
    assert out["described"]["seed"] == 3 and out["described"]["colors"]
    assert out["status"] == 422  # the server refused the version the client let through


def _package_version() -> str:
    return tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]["version"]


def test_the_package_depends_on_httpx_and_pydantic_only_and_the_project_on_it() -> None:
    package = tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]
    assert sorted(re.match(r"[a-z-]+", d).group(0) for d in package["dependencies"]) == ["httpx", "pydantic"]
    project = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    assert f"reflectvlm-client=={package['version']}" in project["dependencies"]
    assert metadata.version("reflectvlm-client") == package["version"] == reflectvlm_client.__version__
    assert "./clients/python" in (REPO / "Makefile").read_text()  # make setup installs it from the tree


def test_the_project_s_wire_models_are_the_package_s() -> None:
    from orchestrator import api, clients
    from orchestrator.dagger.service import DaggerRunRequest
    from orchestrator.episode import MAX_STEPS
    from orchestrator.planners.vlm import DEFAULT_HORIZON, MAX_REFLECT_ROUNDS
    from services.common import http
    from services.sim_worker.assembly.state import MAX_SEED
    from services.sim_worker.assembly.versions import GENERATOR_VERSION, SUPPORTED_GENERATOR_VERSIONS

    assert schemas.__all__ == wire.__all__
    assert all(getattr(schemas, name) is getattr(wire, name) for name in wire.__all__)
    assert api.EpisodeRequest is wire.EpisodeRequest and api.EvaluationRequest is wire.EvaluationRequest
    assert http.ReadinessResponse is wire.ReadinessResponse
    assert http.ValidationErrorResponse is wire.ValidationErrorResponse
    assert issubclass(DaggerRunRequest, wire.RequestModel)
    assert clients.ServiceError is reflectvlm_client.ServiceError
    assert issubclass(clients.HttpSimClient, reflectvlm_client.SimWorkerClient)
    assert issubclass(clients.HttpPolicyClient, reflectvlm_client.VLMServerClient)
    assert issubclass(clients.HttpDynamicsClient, reflectvlm_client.DynamicsServerClient)
    assert (wire.GENERATOR_VERSION, wire.MAX_SEED) == (GENERATOR_VERSION, MAX_SEED)
    assert (wire.MAX_STEPS, wire.DEFAULT_HORIZON, wire.MAX_REFLECT_ROUNDS) == (MAX_STEPS, DEFAULT_HORIZON,
                                                                               MAX_REFLECT_ROUNDS)
    # in a process of the project the models check as the servers do
    schema = wire.TaskSpec.model_json_schema()["properties"]["generator_version"]
    assert schema["enum"] == list(SUPPORTED_GENERATOR_VERSIONS)
    with pytest.raises(ValueError, match="unknown colour.*'teal'.*valid colours are blue"):
        wire.check_colors(["teal"])
