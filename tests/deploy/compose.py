"""docker-compose.yml as data, for the deploy tests: YAML (anchors and merge keys
resolved by PyYAML), compose's ``${VAR:-default}`` interpolation done here (so the
tests need no docker binary), and each service's command, environment, health check
and ports, tied to the code they must match (the CLI's ``SERVICE_APPS``, the settings
classes)."""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import yaml
from pydantic_settings import BaseSettings

from orchestrator.cli.serve import SERVICE_APPS, service_settings
from orchestrator.settings import WorkerSettings, ZeroShotSettings
from services.common.settings import env_prefix, env_var

REPO = Path(__file__).resolve().parents[2]
COMPOSE_FILE = REPO / "docker-compose.yml"
GPU_FILE = REPO / "docker-compose.gpu.yml"
DEPLOYMENT_DOC = REPO / "docs" / "deployment.md"

# ${VAR}, ${VAR:-default}, ${VAR-default}, ${VAR:?error}, ${VAR?error}; $$ is a literal $
_INTERPOLATION = re.compile(r"\$\$|\$\{(?P<name>[A-Za-z_][A-Za-z0-9_]*)(?:(?P<op>:?[-?])(?P<arg>[^}]*))?\}"
                            r"|\$(?P<bare>[A-Za-z_][A-Za-z0-9_]*)")


@dataclass(frozen=True)
class Reference:
    """One ``${...}`` in the file: the variable, its default (``None``: none), where."""

    name: str
    default: str | None
    op: str | None
    where: str


def interpolate(text: str, env: dict[str, str] | None = None) -> str:
    """``text`` with compose's interpolation applied against ``env`` (default: empty,
    so every ``${VAR:-default}`` gives its default)."""
    env = env or {}

    def sub(m: re.Match) -> str:
        if m.group(0) == "$$":
            return "$"
        name = m.group("name") or m.group("bare")
        op, arg = m.group("op"), m.group("arg") or ""
        value = env.get(name)
        if op == ":-":
            return value if value else arg
        if op == "-":
            return value if value is not None else arg
        if op in (":?", "?"):
            if (op == ":?" and not value) or value is None:
                raise ValueError(f"{name} is required: {arg}")
            return value
        return value or ""

    return _INTERPOLATION.sub(sub, text)


def _walk(node: Any, where: str = ""):
    if isinstance(node, dict):
        for key, value in node.items():
            yield from _walk(value, f"{where}.{key}" if where else str(key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _walk(value, f"{where}[{i}]")
    else:
        yield where, node


def references(raw: dict) -> list[Reference]:
    """Every interpolation in the (merged) file."""
    out = []
    for where, value in _walk(raw):
        if isinstance(value, str):
            for m in _INTERPOLATION.finditer(value):
                if m.group(0) != "$$":
                    out.append(Reference(m.group("name") or m.group("bare"), m.group("arg"), m.group("op"), where))
    return out


def resolve(node: Any, env: dict[str, str] | None = None) -> Any:
    if isinstance(node, dict):
        return {k: resolve(v, env) for k, v in node.items()}
    if isinstance(node, list):
        return [resolve(v, env) for v in node]
    if isinstance(node, str):
        return interpolate(node, env)
    return node


def load_raw(path: Path = COMPOSE_FILE) -> dict:
    return yaml.safe_load(path.read_text())


def environment_of(service: dict) -> dict[str, str]:
    env = service.get("environment") or {}
    if isinstance(env, list):  # ["KEY=value", ...]
        env = dict(item.split("=", 1) if "=" in item else (item, "") for item in env)
    return {str(k): "" if v is None else str(v) for k, v in env.items()}


@dataclass
class Port:
    host_ip: str | None
    published: str | None
    target: int


def parse_port(spec: Any) -> Port:
    """Compose's short syntax ``[[host_ip:]published:]target[/proto]`` or the long one."""
    if isinstance(spec, dict):
        return Port(spec.get("host_ip"), str(spec.get("published")) if spec.get("published") else None,
                    int(spec["target"]))
    text = str(spec).split("/", 1)[0]
    parts = text.rsplit(":", 2)
    if len(parts) == 3:
        return Port(parts[0], parts[1], int(parts[2]))
    if len(parts) == 2:
        return Port(None, parts[0], int(parts[1]))
    return Port(None, None, int(parts[0]))


# Settings that wire the services together or say where to listen: written out in the
# compose file and the Kubernetes manifests (never from the shell or a ConfigMap).
WIRING_FIELDS = {"host", "port", "redis_url", "sim_urls", "vlm_url", "dynamics_url"}
# Wiring that may also stay empty/overridable (an optional service)
OPTIONAL_WIRING = {"REFLECTVLM_WORKER_VLM_URL", "REFLECTVLM_ORCH_ZERO_SHOT_URL"}

# What each kind of process reads besides its own settings class, and why.
EXTRA_SETTINGS: dict[str, tuple[type[BaseSettings], ...]] = {
    # POST /v1/dagger/runs starts `reflectvlm dagger`, which enqueues with WorkerSettings
    # (and may start local workers); the zero-shot mode reads ZeroShotSettings.
    "orchestrator": (WorkerSettings, ZeroShotSettings),
}


@dataclass
class ComposeService:
    name: str
    raw: dict  # after YAML merge keys, before interpolation
    spec: dict  # interpolated with an empty environment: the defaults
    command: list[str] = field(default_factory=list)

    @property
    def environment(self) -> dict[str, str]:
        return environment_of(self.spec)

    @property
    def raw_environment(self) -> dict[str, str]:
        return environment_of(self.raw)

    @property
    def cli_service(self) -> str | None:
        """``sim-worker`` etc. for ``reflectvlm serve <name>``; ``None`` otherwise."""
        if self.command[:2] == ["reflectvlm", "serve"] and len(self.command) > 2:
            return self.command[2]
        return None

    @property
    def is_worker(self) -> bool:
        return self.command[:2] == ["reflectvlm", "worker"]

    @property
    def is_redis(self) -> bool:
        return str(self.spec.get("image", "")).split("/")[-1].startswith("redis")

    @property
    def is_app(self) -> bool:
        """Runs one of this project's commands (``reflectvlm ...``)."""
        return bool(self.command) and self.command[0] == "reflectvlm"

    @property
    def settings_class(self) -> type[BaseSettings] | None:
        if self.cli_service is not None:
            if self.cli_service not in SERVICE_APPS:
                return None  # not a service `reflectvlm serve` knows (test_compose says so)
            return service_settings(self.cli_service)
        if self.is_worker:
            return WorkerSettings
        return None

    @property
    def settings_classes(self) -> tuple[type[BaseSettings], ...]:
        primary = self.settings_class
        if primary is None:
            return ()
        return (primary, *EXTRA_SETTINGS.get(self.cli_service or "", ()))

    @property
    def ports(self) -> list[Port]:
        return [parse_port(p) for p in self.spec.get("ports") or []]

    @property
    def healthcheck_test(self) -> list[str]:
        test = (self.spec.get("healthcheck") or {}).get("test") or []
        return [test] if isinstance(test, str) else [str(t) for t in test]

    def healthcheck_url(self) -> str | None:
        for arg in self.healthcheck_test:
            if arg.startswith(("http://", "https://")):
                return arg
        return None

    def container_port(self) -> int | None:
        """The port the process listens on inside its container (``--port`` or its PORT env)."""
        if "--port" in self.command:
            return int(self.command[self.command.index("--port") + 1])
        cls = self.settings_class
        if self.cli_service is not None and cls is not None:
            value = self.environment.get(env_var(cls, "port"))
            return int(value) if value else int(cls.model_fields["port"].default)
        if self.is_redis:
            if "--port" in self.command:
                return int(self.command[self.command.index("--port") + 1])
            return 6379
        return None


def services(path: Path = COMPOSE_FILE, env: dict[str, str] | None = None) -> dict[str, ComposeService]:
    raw = load_raw(path)
    out = {}
    for name, svc in (raw.get("services") or {}).items():
        spec = resolve(svc, env)
        command = spec.get("command") or []
        if isinstance(command, str):
            command = command.split()
        out[name] = ComposeService(name, svc, spec, [str(c) for c in command])
    return out


def settings_from_env(cls: type[BaseSettings], env: dict[str, str]) -> BaseSettings:
    """``cls`` built from ``env`` alone (the variables with its prefix), as a process
    with exactly that environment would build it; call with REFLECTVLM_* cleared from
    ``os.environ``."""
    prefix = env_prefix(cls).upper()
    fields = {name.upper(): name for name in cls.model_fields}
    kwargs = {}
    for key, value in env.items():
        key = key.upper()
        if key.startswith(prefix) and key[len(prefix):] in fields:
            kwargs[fields[key[len(prefix):]]] = value
    return cls(**kwargs)


def url_target(url: str) -> tuple[str, int]:
    parts = urlsplit(url)
    default = {"http": 80, "https": 443, "redis": 6379}.get(parts.scheme, 0)
    return parts.hostname or "", parts.port or default
