"""docker-compose.yml (and the GPU override, the Dockerfiles) against the code: a
compose service that drifts from the CLI, the settings classes or the apps fails
here, with the fix in the message. No Docker engine needed; ``docker-compose config``
validates the files when the binary is installed (``make setup`` installs it)."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from orchestrator.cli import build_parser  # noqa: E402
from orchestrator.cli.serve import SERVICE_APPS  # noqa: E402
from services.common.http import create_app  # noqa: E402
from services.common.settings import env_var, env_vars  # noqa: E402
from tests.deploy.compose import (  # noqa: E402
    COMPOSE_FILE,
    DEPLOYMENT_DOC,
    GPU_FILE,
    OPTIONAL_WIRING,
    REPO,
    WIRING_FIELDS,
    interpolate,
    load_raw,
    references,
    services,
    settings_from_env,
    url_target,
)

SERVICES = services()
APP_SERVICES = [name for name, s in SERVICES.items() if s.is_app]  # `reflectvlm ...` containers
HTTP_SERVICES = [name for name, s in SERVICES.items() if s.cli_service is not None]  # `reflectvlm serve ...`


def _settings_class(svc):
    cls = svc.settings_class
    if cls is None:
        pytest.fail(f"{svc.name}: `{' '.join(svc.command)}` runs no service reflectvlm knows "
                    f"(reflectvlm serve {' | '.join(SERVICE_APPS)}, or reflectvlm worker)")
    return cls


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings built here see only what the test gives them."""
    for key in list(os.environ):
        if key.upper().startswith("REFLECTVLM_"):
            monkeypatch.delenv(key)


def _compose_command() -> list[str] | None:
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    if shutil.which("docker"):
        probe = subprocess.run(["docker", "compose", "version"], capture_output=True, text=True)
        if probe.returncode == 0:
            return ["docker", "compose"]
    return None


# ------------------------------------------------------------------- the files validate


@pytest.mark.parametrize("files", [[COMPOSE_FILE], [COMPOSE_FILE, GPU_FILE]], ids=["base", "with-gpu-override"])
def test_docker_compose_config_validates(files) -> None:
    cmd = _compose_command()
    if cmd is None:
        pytest.skip("neither docker-compose nor the docker compose plugin is installed "
                    "(make setup installs Debian's docker-compose)")
    env = {k: v for k, v in os.environ.items() if not k.upper().startswith("REFLECTVLM_")}
    args = [*cmd, "--project-directory", str(REPO)]
    for f in files:
        args += ["-f", str(f)]
    proc = subprocess.run([*args, "config", "-q"], capture_output=True, text=True, env=env, cwd=REPO, timeout=120)
    assert proc.returncode == 0, f"{' '.join(args)} config -q failed:\n{proc.stdout}\n{proc.stderr}"


def test_the_stack_has_every_service() -> None:
    kinds = {name: (s.cli_service or ("worker" if s.is_worker else "redis" if s.is_redis else "?"))
             for name, s in SERVICES.items()}
    assert sorted(kinds.values()) == sorted(["redis", *SERVICE_APPS, "worker"]), kinds
    assert set(SERVICES) == {"redis", "sim_worker", "vlm_server", "dynamics_server", "orchestrator", "dagger_worker"}


def test_sim_workers_scale() -> None:
    sim = SERVICES["sim_worker"]
    assert not sim.ports, "sim_worker must publish no host ports, so `--scale sim_worker=N` works"
    assert "container_name" not in sim.spec, "a fixed container_name prevents replicas"
    replicas = int((sim.spec.get("deploy") or {}).get("replicas", 1))
    assert replicas >= 2, f"sim_worker should run several replicas by default, got {replicas}"


# ------------------------------------------------------------------- commands


@pytest.mark.parametrize("name", APP_SERVICES)
def test_command_is_a_real_reflectvlm_invocation(name) -> None:
    svc = SERVICES[name]
    assert svc.command and svc.command[0] == "reflectvlm", f"{name}: command should start with reflectvlm"
    try:
        args = build_parser().parse_args(svc.command[1:])
    except SystemExit as exc:
        pytest.fail(f"{name}: `{' '.join(svc.command)}` is rejected by reflectvlm's parser (exit {exc.code})")
    if svc.cli_service is not None:
        assert args.command == "serve" and args.service in SERVICE_APPS
        assert args.host is None, (f"{name}: the bind address comes from REFLECTVLM_*_HOST in the environment, "
                                   "not --host in the command")
    else:
        assert args.command == "worker"


# ------------------------------------------------------------------- ports and health checks


@pytest.mark.parametrize("name", HTTP_SERVICES)
def test_ports_agree_with_the_settings(name) -> None:
    svc = SERVICES[name]
    cls = _settings_class(svc)
    default = cls.model_fields["port"].default
    env_port = svc.environment.get(env_var(cls, "port"))
    assert env_port == str(default), f"{name}: {env_var(cls, 'port')} is {env_port!r}, the code's default is {default}"
    assert svc.container_port() == default
    url = svc.healthcheck_url()
    assert url is not None, f"{name}: no health check URL in {svc.healthcheck_test}"
    assert url_target(url) == ("127.0.0.1", default), f"{name}: health check {url} misses port {default}"
    for port in svc.ports:
        assert port.target == default, f"{name}: publishes container port {port.target}, it listens on {default}"
    for exposed in svc.spec.get("expose") or []:
        assert int(str(exposed).split("/")[0]) == default


@pytest.mark.parametrize("name", HTTP_SERVICES)
def test_health_check_is_readyz_and_the_app_has_it(name) -> None:
    import importlib
    from urllib.parse import urlsplit

    svc = SERVICES[name]
    test = svc.healthcheck_test
    assert test[:3] == ["CMD", "python", "/app/docker/healthcheck.py"], test
    assert (REPO / "docker" / "healthcheck.py").is_file()  # the Dockerfiles COPY docker/ to /app/docker
    path = urlsplit(svc.healthcheck_url()).path
    assert path == "/readyz", f"{name}: the health check must ask /readyz (ready: model loaded), got {path}"
    # the app as `reflectvlm serve` builds it (no lifespan runs: nothing loads)
    settings = settings_from_env(_settings_class(svc), svc.environment)
    _settings_name, module, factory = SERVICE_APPS[svc.cli_service]
    app = getattr(importlib.import_module(module), factory)(settings)
    routes = {getattr(r, "path", None) for r in app.routes}
    assert path in routes, f"{name}: {module}.{factory} has no route {path}"
    assert {"/healthz", "/metrics"} <= routes


def test_redis_health_check() -> None:
    redis = SERVICES["redis"]
    assert "redis-cli" in redis.healthcheck_test and "ping" in redis.healthcheck_test
    assert str(redis.container_port()) in redis.healthcheck_test


@pytest.mark.parametrize("name", [n for n in SERVICES if n != "redis"])
def test_depends_on_what_it_calls_being_healthy(name) -> None:
    svc = SERVICES[name]
    depends = svc.spec.get("depends_on") or {}
    called = set()
    for value in svc.environment.values():
        for url in (u.strip() for u in value.split(",")):
            host, _ = url_target(url) if "://" in url else ("", 0)
            if host in SERVICES and host != name:
                called.add(host)
    for target in called:
        assert target in depends, f"{name} calls {target} ({svc.environment}) but does not depend on it"
        assert depends[target].get("condition") == "service_healthy", f"{name} -> {target}: wait for service_healthy"
        assert SERVICES[target].healthcheck_test, f"{target} has no health check to wait for"
    if name == "orchestrator":
        assert set(depends) == {"redis", "sim_worker", "vlm_server", "dynamics_server"}


# ------------------------------------------------------------------- environment


@pytest.mark.parametrize("name", APP_SERVICES)
def test_every_env_var_is_a_real_setting(name) -> None:
    svc = SERVICES[name]
    known = {var for cls in svc.settings_classes for var in env_vars(cls)}
    unknown = sorted(k for k in svc.environment if k.upper().startswith("REFLECTVLM_") and k.upper() not in known)
    assert not unknown, (f"{name}: {unknown} are not fields of {[c.__name__ for c in svc.settings_classes]} "
                         "(a typo, or a setting that was renamed)")
    assert svc.environment.get("MUJOCO_GL") == "egl"


@pytest.mark.parametrize("name", APP_SERVICES)
def test_every_setting_of_the_service_is_passed(name) -> None:
    svc = SERVICES[name]
    cls = _settings_class(svc)
    missing = {var: cls.model_fields[field].default for field in cls.model_fields
               if (var := env_var(cls, field)) not in svc.environment}
    assert not missing, (f"{name}: add these settings of {cls.__name__} to its environment as "
                         f"VAR: ${{VAR:-default}} (and to docs/deployment.md): {missing}")


@pytest.mark.parametrize("name", APP_SERVICES)
def test_defaults_in_the_compose_file_are_the_code_defaults(name) -> None:
    svc = SERVICES[name]
    raw = svc.raw_environment
    for cls in svc.settings_classes:
        fields = {env_var(cls, f): f for f in cls.model_fields}
        for var, value in raw.items():
            if var not in fields:
                continue
            field = fields[var]
            m = re.fullmatch(r"\$\{(?P<name>[A-Z0-9_]+):-(?P<default>[^}]*)\}", value)
            if field in WIRING_FIELDS and var not in OPTIONAL_WIRING:
                assert m is None, f"{name}: {var} wires the stack; write it out, do not take it from the shell"
                continue
            assert m is not None, f"{name}: {var} is {value!r}; pass it as ${{{var}:-<the code's default>}}"
            assert m["name"] == var, f"{name}: {var} is interpolated from {m['name']}, expected {var}"
            compose_value = getattr(settings_from_env(cls, {var: m["default"]}), field)
            code_value = getattr(cls(), field)
            assert compose_value == code_value, (f"{name}: {var} defaults to {m['default']!r} in the compose file, "
                                                 f"the code's default is {code_value!r}")


@pytest.mark.parametrize("name", HTTP_SERVICES)
def test_binds_all_interfaces_only_inside_its_container_by_explicit_env(name) -> None:
    svc = SERVICES[name]
    cls = _settings_class(svc)
    host = svc.raw_environment.get(env_var(cls, "host"))
    assert host == "0.0.0.0", f"{name}: {env_var(cls, 'host')} is {host!r}; write out 0.0.0.0 (only in containers)"
    assert cls.model_fields["host"].default == "127.0.0.1"  # everywhere else: loopback
    for port in svc.ports:  # published on the host's loopback unless REFLECTVLM_DEPLOY_BIND says otherwise
        assert port.host_ip == "127.0.0.1", f"{name}: publishes {port} beyond loopback by default"


def test_inter_service_urls_point_at_compose_services() -> None:
    kinds = {"sim_urls": "sim-worker", "vlm_url": "vlm-server", "dynamics_url": "dynamics-server",
             "zero_shot_url": "vlm-server"}
    checked = []
    for name in APP_SERVICES:
        svc = SERVICES[name]
        for cls in svc.settings_classes:
            fields = {env_var(cls, f): f for f in cls.model_fields}
            for var, value in svc.environment.items():
                field = fields.get(var)
                if field is None or not value or not (field == "redis_url" or field in kinds):
                    continue
                settings = settings_from_env(cls, {var: value})
                urls = getattr(settings, field)
                for url in urls if isinstance(urls, list) else [urls]:
                    host, port = url_target(url)
                    assert host in SERVICES, f"{name}: {var}={url} names no compose service ({sorted(SERVICES)})"
                    target = SERVICES[host]
                    if field == "redis_url":
                        assert target.is_redis, f"{name}: {var}={url} is not the redis service"
                    else:
                        assert target.cli_service == kinds[field], f"{name}: {var}={url} runs {target.cli_service}"
                    assert port == target.container_port(), f"{name}: {var}={url}, {host} listens on " \
                                                            f"{target.container_port()}"
                    checked.append(var)
    assert {"REFLECTVLM_ORCH_SIM_URLS", "REFLECTVLM_ORCH_VLM_URL", "REFLECTVLM_ORCH_DYNAMICS_URL",
            "REFLECTVLM_ORCH_REDIS_URL", "REFLECTVLM_WORKER_REDIS_URL", "REFLECTVLM_WORKER_SIM_URLS"} <= set(checked)


def test_orchestrator_and_workers_share_one_queue() -> None:
    orch, worker = SERVICES["orchestrator"].environment, SERVICES["dagger_worker"].environment
    shared = {k: v for k, v in worker.items() if k.startswith("REFLECTVLM_WORKER_")}
    assert shared and all(orch.get(k) == v for k, v in shared.items()), \
        "the orchestrator enqueues with the same REFLECTVLM_WORKER_* the workers pull with"


def test_compose_only_variables_are_documented() -> None:
    setting_vars = set()
    for svc in SERVICES.values():
        for cls in svc.settings_classes:
            setting_vars |= set(env_vars(cls))
    section = DEPLOYMENT_DOC.read_text()
    refs = references(load_raw(COMPOSE_FILE)) + references(load_raw(GPU_FILE))
    for ref in refs:
        if ref.name in setting_vars:
            continue
        assert ref.name.startswith("REFLECTVLM_DEPLOY_"), (f"{ref.where}: ${{{ref.name}}} is neither a setting "
                                                          "nor a REFLECTVLM_DEPLOY_* compose variable")
        assert f"`{ref.name}`" in section, f"docs/deployment.md does not document {ref.name}"
        assert ref.op == ":-" and ref.default, f"{ref.where}: give {ref.name} a default (${{{ref.name}:-...}})"


def test_volumes_for_models_data_and_runs() -> None:
    def mounts(name):
        return {str(v).split(":")[1] for v in SERVICES[name].spec.get("volumes") or []}

    for name in ("orchestrator", "dagger_worker"):
        assert {"/checkpoints", "/app/runs", "/app/data"} <= mounts(name), name
    for name in ("vlm_server", "dynamics_server"):  # external checkpoints; DAgger's iter_k/checkpoint to reload
        assert {"/checkpoints", "/app/runs"} <= mounts(name), name
    assert any(str(v).endswith(":/data") for v in SERVICES["redis"].spec["volumes"])


# ------------------------------------------------------------------- GPU override and images


def test_gpu_override_reserves_a_gpu_for_the_model_servers() -> None:
    override = {name: interpolate_tree(svc) for name, svc in (load_raw(GPU_FILE)["services"]).items()}
    assert set(override) == {"vlm_server", "dynamics_server"}
    for name, svc in override.items():
        assert svc["build"]["dockerfile"] == "docker/Dockerfile.gpu"
        devices = svc["deploy"]["resources"]["reservations"]["devices"]
        assert any(d.get("driver") == "nvidia" and "gpu" in d.get("capabilities", []) for d in devices), name
        for d in devices:  # docker-compose v1 refuses anything else at `up` (config -q does not check it)
            assert isinstance(d.get("count", "all"), int) or d["count"] == "all", f"{name}: count {d['count']!r}"
    for name in ("vlm_server", "dynamics_server"):  # on the GPU they reserve, not the CPU
        env = override[name]["environment"]
        assert settings_from_env(SERVICES[name].settings_class, env).device == "cuda", name
    assert settings_from_env(SERVICES["vlm_server"].settings_class,
                             override["vlm_server"]["environment"]).dtype == "float16"


def interpolate_tree(node):
    if isinstance(node, dict):
        return {k: interpolate_tree(v) for k, v in node.items()}
    if isinstance(node, list):
        return [interpolate_tree(v) for v in node]
    return interpolate(node) if isinstance(node, str) else node


def _torch_pin() -> str:
    import tomllib

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    pin = next(d for d in deps if re.match(r"torch\s*==", d))
    return pin.split("==", 1)[1].strip()


@pytest.mark.parametrize("dockerfile", ["docker/Dockerfile", "docker/Dockerfile.gpu"])
def test_dockerfiles(dockerfile) -> None:
    text = (REPO / dockerfile).read_text()
    for pkg in ("libegl1", "libgl1-mesa-dri", "libegl-mesa0"):
        assert pkg in text, f"{dockerfile} lacks {pkg} (headless MuJoCo rendering)"
    assert f"ARG TORCH_VERSION={_torch_pin()}" in text, f"{dockerfile}: torch differs from pyproject.toml's pin"
    assert "MUJOCO_GL=egl" in text and "pip install --no-deps -e ." in text
    for src in re.findall(r"^COPY (\S+) ", text, flags=re.M):
        assert (REPO / src).exists(), f"{dockerfile} copies {src}, which does not exist"
    entry = REPO / "docker" / "entrypoint.sh"
    assert entry.is_file() and os.access(entry, os.X_OK)
    if dockerfile.endswith("Dockerfile"):
        assert re.search(r"^FROM python:3\.11-slim$", text, flags=re.M)
        assert "--index-url" in text and "https://download.pytorch.org/whl/cpu" in text
    else:
        assert re.search(r"^ARG CUDA_IMAGE=nvidia/cuda:\S+runtime\S*$", text, flags=re.M)
    build = {svc.spec["build"]["dockerfile"] for svc in SERVICES.values() if "build" in svc.spec}
    assert build == {"docker/Dockerfile"}


def test_dockerignore_keeps_the_context_small_and_secret_free() -> None:
    lines = {ln.strip() for ln in (REPO / ".dockerignore").read_text().splitlines()}
    for entry in (".venv", "data", "runs", ".git", "**/__pycache__", ".env", "tests"):
        assert entry in lines, f".dockerignore should exclude {entry}"


# ------------------------------------------------------------------- the scripts in the image


def test_healthcheck_script_reports_readiness(live_server) -> None:
    ready = {"now": False}
    app = create_app("probe", "0", ready_check=lambda: ready["now"])
    base = live_server(app)
    script = [sys.executable, str(REPO / "docker" / "healthcheck.py")]

    def run(url):
        return subprocess.run([*script, url, "2"], capture_output=True, text=True, timeout=30)

    not_ready = run(f"{base}/readyz")
    assert not_ready.returncode == 1 and "503" in not_ready.stderr
    ready["now"] = True
    assert run(f"{base}/readyz").returncode == 0
    from tests.helpers import free_port

    nobody = run(f"http://127.0.0.1:{free_port()}/readyz")
    assert nobody.returncode == 1 and nobody.stderr


def test_entrypoint_runs_the_command() -> None:
    sh = shutil.which("sh")
    if sh is None:
        pytest.skip("no sh")
    out = subprocess.run([sh, str(REPO / "docker" / "entrypoint.sh"), "echo", "hello"], capture_output=True,
                         text=True, timeout=30)
    assert out.returncode == 0 and out.stdout.strip() == "hello"


def test_interpolation_helper_matches_compose() -> None:
    assert interpolate("${A:-x}") == "x" and interpolate("${A:-x}", {"A": "y"}) == "y"
    assert interpolate("${A:-x}", {"A": ""}) == "x" and interpolate("${A-x}", {"A": ""}) == ""
    assert interpolate("$${A}") == "${A}" and interpolate("a${B}c", {"B": "b"}) == "abc"
    assert COMPOSE_FILE.is_file()
