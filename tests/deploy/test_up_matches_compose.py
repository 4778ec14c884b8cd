"""`reflectvlm up` (orchestrator.up.Stack) and docker-compose.yml are two ways to run
one system: the same services on the same ports, every setting that is not an
address the same. Checked on a real Stack (a sim worker and the orchestrator; Redis
reused), reading what each child was actually started with from /proc."""

from __future__ import annotations

import os
import sys
import uuid

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402

from orchestrator.cli import build_parser  # noqa: E402
from orchestrator.cli.serve import service_settings  # noqa: E402
from orchestrator.settings import (  # noqa: E402
    OrchestratorSettings,
    WorkerSettings,
    ZeroShotSettings,  # noqa: E402
)
from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import Stack, redis_answers  # noqa: E402
from services.common import settings as settings_module  # noqa: E402
from tests.deploy.compose import services, settings_from_env, url_target  # noqa: E402

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
COMPOSE = services()
BY_CLI = {svc.cli_service: svc for svc in COMPOSE.values() if svc.cli_service}
# Addresses: where each process listens and whom it calls. They differ by design
# (0.0.0.0 and service names in containers, loopback and free ports here) and are
# checked for consistency instead.
ADDRESS_FIELDS = {"host", "port", "redis_url", "sim_urls", "vlm_url", "dynamics_url"}


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Children inherit this environment: only the test decides what they get."""
    for key in list(os.environ):
        if key.upper().startswith("REFLECTVLM_"):
            monkeypatch.delenv(key)


def test_stack_default_ports_are_the_compose_ports(clean_env) -> None:
    ports = Stack(sim_workers=3)._ports()  # without --port-base: the settings' ports
    assert ports["orchestrator"] == BY_CLI["orchestrator"].container_port() == 8000
    assert ports["sim_workers"][0] == BY_CLI["sim-worker"].container_port() == 8001
    assert ports["vlm_server"] == BY_CLI["vlm-server"].container_port() == 8002
    assert ports["dynamics_server"] == BY_CLI["dynamics-server"].container_port() == 8003
    # further local sim workers take the next free ports; in compose they are replicas of one service
    assert len(set(ports["sim_workers"])) == 3 and not set(ports["sim_workers"][1:]) & {8000, 8002, 8003}


def _proc(pid: int, what: str) -> list[str]:
    with open(f"/proc/{pid}/{what}", "rb") as f:
        return [part.decode() for part in f.read().split(b"\0") if part]


def _diff(cls, compose_env: dict[str, str], stack_env: dict[str, str], ignore: set[str]) -> dict:
    compose = settings_from_env(cls, compose_env)
    stack = settings_from_env(cls, stack_env)
    return {f: (getattr(compose, f), getattr(stack, f)) for f in cls.model_fields
            if f not in ignore and getattr(compose, f) != getattr(stack, f)}


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads the children's /proc/<pid>/environ")
@pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")
def test_stack_children_get_the_compose_settings(clean_env, tmp_path) -> None:
    prefix = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    isolation = {"REFLECTVLM_ORCH_REDIS_PREFIX": prefix, "REFLECTVLM_ORCH_RUNS_DIR": str(tmp_path / "runs")}
    stack = Stack(sim_workers=1, port_base=0, redis_url=REDIS_URL, vlm=False, log_dir=tmp_path / "logs",
                  env=isolation, ready_timeout=60, dagger_workers=1)
    try:
        with stack:
            children = {p.name: p for p in stack.processes if p.name not in ("redis", "dagger-worker")}
            assert set(children) == {"sim-worker", "orchestrator"}
            dagger_worker = next(p for p in stack.processes if p.name == "dagger-worker")
            started = {}
            for name, proc in children.items():
                # every child answers its readiness probe, as compose's health checks ask
                assert httpx.get(f"{proc.url}/readyz", timeout=5).status_code == 200, name
                cmdline = _proc(proc.process.pid, "cmdline")
                environ = dict(item.split("=", 1) for item in _proc(proc.process.pid, "environ") if "=" in item)
                assert cmdline[1:3] == ["-m", "orchestrator.cli"], cmdline
                args = build_parser().parse_args(cmdline[3:])
                compose_args = build_parser().parse_args(BY_CLI[name].command[1:])
                assert (args.command, args.service) == (compose_args.command, compose_args.service) == ("serve", name)
                assert args.host == "127.0.0.1", f"{name} should listen on loopback locally, got {args.host}"
                assert proc.url == f"http://127.0.0.1:{args.port}"
                started[name] = (args, environ)

            # not an address: equal to what the compose file gives the same service
            for name, (_args, environ) in started.items():
                svc = BY_CLI[name]
                cls = service_settings(name)
                ignore = ADDRESS_FIELDS | {k.removeprefix(settings_module.env_prefix(cls)).lower() for k in isolation}
                assert not _diff(cls, svc.environment, environ, ignore), \
                    f"{name}: `reflectvlm up` and docker-compose.yml differ (compose, up): " \
                    f"{_diff(cls, svc.environment, environ, ignore)}"
            orch_compose = BY_CLI["orchestrator"].environment
            orch_env = started["orchestrator"][1]
            for cls in (WorkerSettings, ZeroShotSettings):  # what the orchestrator also reads
                assert not _diff(cls, orch_compose, orch_env, ADDRESS_FIELDS | {"base_url"}), cls.__name__

            # addresses: the orchestrator calls exactly the children this stack started
            orch = settings_from_env(OrchestratorSettings, orch_env)
            sim_args = started["sim-worker"][0]
            assert orch.sim_urls == stack.urls["sim_workers"] == [f"http://127.0.0.1:{sim_args.port}"]
            assert orch.redis_url == stack.urls["redis"] == REDIS_URL
            assert orch.redis_prefix == prefix
            # ... as in compose, where it calls the services by name on the same ports
            compose_orch = settings_from_env(OrchestratorSettings, orch_compose)
            assert [url_target(u) for u in compose_orch.sim_urls] == [("sim_worker", 8001)]
            assert url_target(compose_orch.redis_url) == ("redis", 6379)

            # the DAgger worker: compose's dagger_worker command and settings; it pulls from the
            # Redis the orchestrator enqueues on and steps on this stack's sim workers
            cmdline = _proc(dagger_worker.process.pid, "cmdline")
            environ = dict(item.split("=", 1) for item in _proc(dagger_worker.process.pid, "environ") if "=" in item)
            assert build_parser().parse_args(cmdline[3:]).command == COMPOSE["dagger_worker"].command[1] == "worker"
            compose_worker_env = COMPOSE["dagger_worker"].environment
            assert not _diff(WorkerSettings, compose_worker_env, environ, ADDRESS_FIELDS), \
                _diff(WorkerSettings, compose_worker_env, environ, ADDRESS_FIELDS)
            worker = settings_from_env(WorkerSettings, environ)
            assert worker.redis_url == settings_from_env(WorkerSettings, orch_env).redis_url == REDIS_URL
            assert worker.sim_urls == stack.urls["sim_workers"]
            compose_worker = settings_from_env(WorkerSettings, compose_worker_env)
            assert url_target(compose_worker.redis_url) == ("redis", 6379)
            assert [url_target(u) for u in compose_worker.sim_urls] == [("sim_worker", 8001)]
    finally:
        EpisodeStore(REDIS_URL, prefix=prefix).clear()
