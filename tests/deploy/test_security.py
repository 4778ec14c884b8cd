"""Access control and observability of the deployed services (DESIGN.md 9, 2): every
service under real uvicorn on loopback with a bearer token and a body limit (the
shipped VLM, a tiny dynamics model, the real Redis behind the orchestrator).

* without the token every route but the probes is refused (401), ``/admin/*`` too,
  and accepted with it;
* a body over the limit is a 413 on every service;
* ``/metrics`` parses as Prometheus text and has request counts, latency histograms
  and, where a service has them, batch sizes, queue depths and the model version;
* an ``X-Request-Id`` sent to the orchestrator reaches every service its episode
  calls (their own request logs say so) and is echoed;
* loopback is the default bind address; no pickle and no unsafe ``torch.load``.
"""

from __future__ import annotations

import ast
import contextlib
import logging
import os
import re
import time
import uuid
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402
import torch  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from orchestrator.api import create_orchestrator_app  # noqa: E402
from orchestrator.settings import OrchestratorSettings  # noqa: E402
from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import redis_answers  # noqa: E402
from services.common.http import PUBLIC_PATHS, REQUEST_ID_HEADER, get_request_id  # noqa: E402
from services.common.settings import (  # noqa: E402
    DynamicsServerSettings,
    ServiceSettings,
    SimWorkerSettings,
    VLMServerSettings,
)
from services.dynamics_server.app import create_dynamics_app  # noqa: E402
from services.dynamics_server.model import DynamicsModel, TinyDynamicsSpec  # noqa: E402
from services.sim_worker.app import create_sim_app  # noqa: E402
from services.vlm_server.app import create_vlm_app  # noqa: E402
from tests.helpers import serve_app, wait_for_http  # noqa: E402

torch.set_num_threads(1)

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
REPO = Path(__file__).resolve().parents[2]
SERVICE_TOKEN = "service-secret"  # sim, VLM, dynamics; the orchestrator sends it to them
API_TOKEN = "api-secret"  # the orchestrator's own API
MAX_BODY = 1024 * 1024  # large enough for the images an episode sends
SERVICES = ("sim_worker", "vlm_server", "dynamics_server", "orchestrator")
TASK = {"seed": 3}
TINY_DYNAMICS = TinyDynamicsSpec(image_size=32, vae_channels=(8, 16), unet_channels=(16, 32), norm_groups=8,
                                 text_hidden=32, attention_head_dim=8, text_layers=1)


class Deployment:
    """The four services, each with its URL, app and the token it wants."""

    def __init__(self) -> None:
        self.urls: dict[str, str] = {}
        self.apps: dict[str, object] = {}
        self.tokens: dict[str, str] = {}

    def headers(self, name: str, **extra: str) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.tokens[name]}", **extra}


class RequestLog(logging.Handler):
    """Every request a service in this process logs: (path, status, its request id),
    read from the request's context as the service's own JSON log line would be."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.entries: list[tuple[str, int, str | None]] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.name == "reflectvlm.http" and hasattr(record, "status"):
            path = str(record.args[1]) if isinstance(record.args, tuple) and len(record.args) > 1 else ""
            self.entries.append((path, int(record.status), get_request_id()))


@pytest.fixture(scope="module")
def request_log():
    handler = RequestLog()
    logger = logging.getLogger("reflectvlm.http")
    level = logger.level
    logger.addHandler(handler)
    logger.setLevel(logging.INFO)
    yield handler
    logger.removeHandler(handler)
    logger.setLevel(level)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("deploy-models")
    DynamicsModel.build(TINY_DYNAMICS, seed=0, num_inference_steps=2, guidance_scale=2.0,
                        image_guidance_scale=1.5).save(root / "dyn")
    # the VLM server serves the shipped default: a trained policy proposes actions (an
    # untrained one may say `done` at once, and the episode would never imagine)
    shipped = VLMServerSettings().checkpoint_path()
    if not (shipped / "config.json").is_file():
        pytest.skip(f"the shipped VLM checkpoint {shipped} is missing")
    return {"dyn": root / "dyn", "vlm_default": shipped}


@pytest.fixture(scope="module")
def deployment(checkpoints, request_log, tmp_path_factory):
    if not redis_answers(REDIS_URL):
        pytest.skip(f"no Redis answers at {REDIS_URL}")
    prefix = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    common = {"port": 0, "max_body_bytes": MAX_BODY}
    dep = Deployment()
    with contextlib.ExitStack() as stack:
        def start(name, app, token):
            # one at a time: two checkpoints loading at once in one process can collide
            # (transformers and diffusers both load through meta-device initialisation)
            dep.apps[name], dep.tokens[name] = app, token
            dep.urls[name] = stack.enter_context(serve_app(app))
            wait_for_http(f"{dep.urls[name]}/readyz", timeout=120)

        start("sim_worker", create_sim_app(SimWorkerSettings(auth_token=SERVICE_TOKEN, **common)), SERVICE_TOKEN)
        start("vlm_server", create_vlm_app(VLMServerSettings(
            auth_token=SERVICE_TOKEN, checkpoint=str(checkpoints["vlm_default"]), torch_threads=1, **common)),
            SERVICE_TOKEN)
        start("dynamics_server", create_dynamics_app(DynamicsServerSettings(  # reloads its tmp checkpoint too
            auth_token=SERVICE_TOKEN, checkpoint=str(checkpoints["dyn"]), torch_threads=1,
            reload_roots=[str(checkpoints["dyn"].parent)], **common)), SERVICE_TOKEN)
        orch = OrchestratorSettings(
            auth_token=API_TOKEN, service_auth_token=SERVICE_TOKEN, redis_url=REDIS_URL, redis_prefix=prefix,
            runs_dir=str(tmp_path_factory.mktemp("deploy-runs")), sim_urls=[dep.urls["sim_worker"]],
            vlm_url=dep.urls["vlm_server"], dynamics_url=dep.urls["dynamics_server"], service_retries=0,
            episode_workers=1, **common)
        start("orchestrator", create_orchestrator_app(orch), API_TOKEN)
        try:
            yield dep
        finally:
            EpisodeStore(REDIS_URL, prefix=prefix).clear()


def _routes(app) -> list[tuple[str, str]]:
    """(method, path) of every route, path parameters filled in."""
    out = []
    for route in app.routes:
        path = getattr(route, "path", None)
        if not path:
            continue
        for method in sorted(getattr(route, "methods", None) or {"GET"}):
            if method != "HEAD":
                out.append((method, re.sub(r"\{[^}]+\}", "x", path)))
    return out


# ------------------------------------------------------------------- bearer token


@pytest.mark.parametrize("name", SERVICES)
def test_every_route_but_the_probes_needs_the_token(deployment, name) -> None:
    routes = [(m, p) for m, p in _routes(deployment.apps[name]) if p not in PUBLIC_PATHS]
    assert routes
    if name in ("vlm_server", "dynamics_server"):
        assert ("POST", "/admin/reload") in routes
    base = deployment.urls[name]
    for method, path in routes:
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": deployment.tokens[name]}):
            resp = httpx.request(method, f"{base}{path}", headers=headers, json={}, timeout=10)
            assert resp.status_code == 401, f"{name} {method} {path} with {headers}: {resp.status_code} {resp.text}"
            assert "bearer token" in resp.json()["error"]
    for path in sorted(PUBLIC_PATHS):  # probes and scraping stay open
        assert httpx.get(f"{base}{path}", timeout=10).status_code == 200, f"{name} {path}"


@pytest.mark.parametrize("name", ["vlm_server", "dynamics_server"])
def test_admin_reload_accepts_the_token(deployment, checkpoints, name) -> None:
    checkpoint = str(checkpoints["vlm_default" if name == "vlm_server" else "dyn"])  # what it serves now
    url = f"{deployment.urls[name]}/admin/reload"
    assert httpx.post(url, json={"checkpoint": checkpoint}, timeout=60).status_code == 401
    resp = httpx.post(url, json={"checkpoint": checkpoint}, headers=deployment.headers(name), timeout=120)
    assert resp.status_code == 200, resp.text
    assert resp.json()["model_version"] == resp.json()["previous_version"]


@pytest.mark.parametrize("name", ["vlm_server", "dynamics_server"])
def test_admin_reload_with_the_token_loads_only_under_the_reload_roots(deployment, name, tmp_path) -> None:
    url = f"{deployment.urls[name]}/admin/reload"
    for checkpoint in ("/etc", str(tmp_path / "nothing-here"), "../../../../../../etc", "~root"):
        body = {"checkpoint": checkpoint}
        assert httpx.post(url, json=body, timeout=10).status_code == 401  # the token first, before any path
        resp = httpx.post(url, json=body, headers=deployment.headers(name), timeout=60)
        if checkpoint.startswith("~"):  # a name under a root (no home expansion), which is not there
            assert resp.status_code == 422 and "does not exist" in resp.text, resp.text
            continue
        assert resp.status_code == 403, f"{checkpoint}: {resp.status_code} {resp.text}"
        assert "_RELOAD_ROOTS" in resp.json()["error"] and "exist" not in resp.json()["error"], resp.text


def test_orchestrator_api_accepts_the_token(deployment) -> None:
    base = deployment.urls["orchestrator"]
    body = {"task": TASK, "mode": "expert", "max_steps": 1}
    assert httpx.post(f"{base}/v1/episodes", json=body, timeout=10).status_code == 401
    resp = httpx.post(f"{base}/v1/episodes", json=body, headers=deployment.headers("orchestrator"), timeout=10)
    assert resp.status_code == 202, resp.text
    record = _wait_episode(deployment, resp.json()["episode_id"])
    # the orchestrator sent its service token on to the sim worker, or the episode would fail
    assert record["status"] == "completed", record
    missing = httpx.get(f"{base}/v1/episodes/nope", headers=deployment.headers("orchestrator"), timeout=10)
    assert missing.status_code == 404


def test_services_token_is_not_the_api_token(deployment) -> None:
    sim = deployment.urls["sim_worker"]
    wrong = httpx.post(f"{sim}/v1/describe", json={"task": TASK}, headers=deployment.headers("orchestrator"))
    assert wrong.status_code == 401
    ok = httpx.post(f"{sim}/v1/describe", json={"task": TASK}, headers=deployment.headers("sim_worker"))
    assert ok.status_code == 200, ok.text


# ------------------------------------------------------------------- body size


@pytest.mark.parametrize("name", SERVICES)
def test_oversized_body_is_413(deployment, name) -> None:
    path = {"sim_worker": "/v1/step", "vlm_server": "/v1/propose", "dynamics_server": "/v1/imagine",
            "orchestrator": "/v1/episodes"}[name]
    body = b'{"pad": "' + b"x" * MAX_BODY + b'"}'
    for headers in (deployment.headers(name), {}):  # the size is checked before the token
        resp = httpx.post(f"{deployment.urls[name]}{path}", content=body,
                          headers={"content-type": "application/json", **headers}, timeout=30)
        assert resp.status_code == 413, f"{name}: {resp.status_code} {resp.text[:200]}"
        assert f"at most {MAX_BODY}" in resp.json()["error"]
    small = httpx.post(f"{deployment.urls[name]}{path}", json={}, headers=deployment.headers(name), timeout=30)
    assert small.status_code == 422  # under the limit: on to validation


def test_oversized_chunked_body_is_413(deployment) -> None:
    def chunks():
        for _ in range(MAX_BODY // 65536 + 2):
            yield b" " * 65536
        yield b'{"task": {"seed": 3}}'

    resp = httpx.post(f"{deployment.urls['sim_worker']}/v1/describe", content=chunks(),
                      headers={"content-type": "application/json", **deployment.headers("sim_worker")}, timeout=30)
    assert resp.status_code == 413, resp.status_code
    assert f"at most {MAX_BODY}" in resp.json()["error"]


# ------------------------------------------------------------------- metrics

REQUIRED_METRICS = {
    # everyone: request counts and latency histograms (services/common/http.py)
    "*": {"reflectvlm_http_requests": "counter", "reflectvlm_http_request_duration_seconds": "histogram",
          "reflectvlm_http_requests_in_flight": "gauge"},
    "sim_worker": {"reflectvlm_sim_primitive_seconds": "histogram", "reflectvlm_sim_cached_scenes": "gauge",
                   "reflectvlm_sim_cache_events": "counter"},
    "vlm_server": {"reflectvlm_vlm_batch_size": "histogram", "reflectvlm_vlm_queue_depth": "gauge",
                   "reflectvlm_vlm_model_info": "gauge"},
    "dynamics_server": {"reflectvlm_dyn_batch_size": "histogram", "reflectvlm_dyn_queue_depth": "gauge",
                        "reflectvlm_dyn_model_info": "gauge"},
    "orchestrator": {"reflectvlm_orch_episodes_queued": "gauge", "reflectvlm_orch_episodes_running": "gauge",
                     "reflectvlm_orch_episodes": "counter", "reflectvlm_orch_service_call_seconds": "histogram",
                     "reflectvlm_orch_service_call_retries": "counter", "reflectvlm_dagger_jobs": "gauge",
                     "reflectvlm_dagger_queue_up": "gauge"},
}


@pytest.mark.parametrize("name", SERVICES)
def test_metrics_parse_and_have_counts_latencies_batches_queues_versions(deployment, name) -> None:
    base = deployment.urls[name]
    assert httpx.get(f"{base}/healthz").status_code == 200
    text = httpx.get(f"{base}/metrics").text  # no token needed: scrapers have none
    families = {f.name: f for f in text_string_to_metric_families(text)}
    required = {**REQUIRED_METRICS["*"], **REQUIRED_METRICS[name]}
    for metric, kind in required.items():
        assert metric in families, f"{name}: /metrics lacks {metric}"
        assert families[metric].type == kind, f"{name}: {metric} is a {families[metric].type}, expected {kind}"
    counts = [s for s in families["reflectvlm_http_requests"].samples if s.name.endswith("_total")
              and s.labels == {"route": "/healthz", "method": "GET", "status": "200"}]
    assert counts and counts[0].value >= 1
    buckets = [s for s in families["reflectvlm_http_request_duration_seconds"].samples
               if s.name.endswith("_bucket") and s.labels.get("route") == "/healthz"]
    assert buckets and buckets[-1].labels["le"] == "+Inf" and buckets[-1].value >= 1
    if name in ("vlm_server", "dynamics_server"):
        info = families[f"reflectvlm_{'vlm' if name == 'vlm_server' else 'dyn'}_model_info"].samples
        assert [s.labels["version"] for s in info if s.value == 1], f"{name}: no model version in /metrics"


# ------------------------------------------------------------------- request ids


def _wait_episode(deployment, episode_id: str, timeout: float = 120.0) -> dict:
    base = deployment.urls["orchestrator"]
    deadline = time.monotonic() + timeout
    while True:
        resp = httpx.get(f"{base}/v1/episodes/{episode_id}", headers=deployment.headers("orchestrator"), timeout=10)
        assert resp.status_code == 200, resp.text
        if resp.json()["status"] != "running":
            return resp.json()
        assert time.monotonic() < deadline, f"episode {episode_id} still running"
        time.sleep(0.05)


def test_request_id_reaches_every_service_an_episode_calls(deployment, request_log) -> None:
    rid = f"deploy-test-{uuid.uuid4().hex[:12]}"
    base = deployment.urls["orchestrator"]
    request_log.entries.clear()
    # reflect-diffusion: the sim (reset, step), the VLM (propose, reflect), the dynamics server (imagine)
    resp = httpx.post(f"{base}/v1/episodes", json={"task": TASK, "mode": "reflect-diffusion", "horizon": 1,
                                                   "max_steps": 2},
                      headers=deployment.headers("orchestrator", **{REQUEST_ID_HEADER: rid}), timeout=10)
    assert resp.status_code == 202, resp.text
    assert resp.headers[REQUEST_ID_HEADER] == rid  # echoed
    record = _wait_episode(deployment, resp.json()["episode_id"])
    assert record["status"] == "completed", record
    assert record["request_id"] == rid
    seen = {path for path, _status, request_id in request_log.entries if request_id == rid}
    expected = {"/v1/episodes", "/v1/reset", "/v1/step", "/v1/propose", "/v1/reflect", "/v1/imagine"}
    assert expected <= seen, f"request id {rid} did not reach {sorted(expected - seen)}; saw {request_log.entries}"
    strays = [e for e in request_log.entries if e[0] in expected - {"/v1/episodes"} and e[2] != rid]
    assert not strays, f"service calls of the episode under another request id: {strays}"

    # the orchestrator's own view of those calls: one latency histogram per service and path
    text = httpx.get(f"{base}/metrics").text
    calls = {(s.labels["service"], s.labels["path"]): s.value for f in text_string_to_metric_families(text)
             if f.name == "reflectvlm_orch_service_call_seconds" for s in f.samples
             if s.name.endswith("_count") and s.labels["outcome"] == "ok"}
    for key in [("sim", "/v1/reset"), ("sim", "/v1/step"), ("vlm", "/v1/propose"), ("vlm", "/v1/reflect"),
                ("dynamics", "/v1/imagine")]:
        assert calls.get(key, 0) >= 1, f"no ok call {key} in the orchestrator's /metrics: {calls}"


@pytest.mark.parametrize("name", SERVICES)
def test_request_id_is_echoed_or_made(deployment, name) -> None:
    base = deployment.urls[name]
    assert httpx.get(f"{base}/healthz", headers={REQUEST_ID_HEADER: "abc-123"}).headers[REQUEST_ID_HEADER] == "abc-123"
    made = httpx.get(f"{base}/healthz").headers[REQUEST_ID_HEADER]
    assert re.fullmatch(r"[0-9a-f]{32}", made)
    refused = httpx.get(f"{base}/nope").headers[REQUEST_ID_HEADER]  # a 401 carries one too
    assert re.fullmatch(r"[0-9a-f]{32}", refused)
    bad = httpx.get(f"{base}/healthz", headers={REQUEST_ID_HEADER: "no spaces allowed " + "x" * 200})
    assert bad.headers[REQUEST_ID_HEADER] != "no spaces allowed" and re.fullmatch(
        r"[0-9a-f]{32}", bad.headers[REQUEST_ID_HEADER])


# ------------------------------------------------------------------- defaults: loopback, no pickle


def test_services_bind_loopback_by_default(monkeypatch) -> None:
    import inspect

    from orchestrator.cli import build_parser
    from orchestrator.processes import spawn_service
    from orchestrator.up import Stack

    for key in list(os.environ):
        if key.upper().startswith("REFLECTVLM_"):
            monkeypatch.delenv(key)
    classes = [SimWorkerSettings, VLMServerSettings, DynamicsServerSettings, OrchestratorSettings]
    assert set(classes) >= set(ServiceSettings.__subclasses__()), "a service settings class is not checked here"
    for cls in classes:
        assert cls().host == "127.0.0.1", cls.__name__
    for service in ("sim-worker", "vlm-server", "dynamics-server", "orchestrator"):
        assert build_parser().parse_args(["serve", service]).host is None  # then the settings decide
    assert build_parser().parse_args(["up"]).host == "127.0.0.1"
    assert Stack().host == "127.0.0.1"
    assert inspect.signature(spawn_service).parameters["host"].default == "127.0.0.1"
    orch = OrchestratorSettings()
    for url in (*orch.sim_urls, orch.vlm_url, orch.redis_url):  # and calls loopback by default
        assert "127.0.0.1" in url, url


UNSAFE_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}


def _unsafe_calls(path: Path) -> list[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    problems, torch_names, rq_names = [], {"torch"}, set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] in UNSAFE_MODULES:
                    problems.append(f"{path}:{node.lineno}: import {alias.name}")
                if alias.name == "torch":
                    torch_names.add(alias.asname or "torch")
        elif isinstance(node, ast.ImportFrom) and node.module:
            root = node.module.split(".")[0]
            if root in UNSAFE_MODULES:
                problems.append(f"{path}:{node.lineno}: from {node.module} import ...")
            if node.module == "torch" and any(a.name == "load" for a in node.names):
                problems.append(f"{path}:{node.lineno}: from torch import load (call torch.load(..., "
                                "weights_only=True))")
            if root == "rq":
                rq_names |= {a.asname or a.name for a in node.names}
    for node in ast.walk(tree):
        if not isinstance(node, ast.Call):
            continue
        func = node.func
        kwargs = {k.arg: k.value for k in node.keywords if k.arg}
        if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
            owner, attr = func.value.id, func.attr
            if owner in torch_names and attr == "load":
                flag = kwargs.get("weights_only")
                if not (isinstance(flag, ast.Constant) and flag.value is True):
                    problems.append(f"{path}:{node.lineno}: torch.load without weights_only=True")
            if owner in {"np", "numpy"} and attr == "load":
                flag = kwargs.get("allow_pickle")
                if isinstance(flag, ast.Constant) and flag.value is True:
                    problems.append(f"{path}:{node.lineno}: numpy.load(allow_pickle=True)")
            if owner in {"pd", "pandas"} and attr == "read_pickle":
                problems.append(f"{path}:{node.lineno}: pandas.read_pickle")
            if owner in rq_names and attr in {"fetch", "fetch_many", "create"} and "serializer" not in kwargs:
                problems.append(f"{path}:{node.lineno}: rq {owner}.{attr} without serializer= (RQ pickles by default)")
        elif isinstance(func, ast.Name) and func.id in rq_names and "serializer" not in kwargs:
            if func.id in {"Queue", "Job", "Worker", "SimpleWorker", "RQScheduler"} or func.id.endswith("Registry"):
                problems.append(f"{path}:{node.lineno}: rq {func.id}(...) without serializer= "
                                "(RQ pickles by default)")
    return problems


def test_no_pickle_and_no_unsafe_torch_load() -> None:
    files = sorted(p for d in ("services", "orchestrator") for p in (REPO / d).rglob("*.py"))
    assert len(files) > 20
    problems = [problem for path in files for problem in _unsafe_calls(path)]
    assert not problems, "unsafe deserialization:\n" + "\n".join(problems)


def test_the_unsafe_call_scanner_finds_what_it_should(tmp_path) -> None:
    bad = tmp_path / "bad.py"
    bad.write_text("import pickle\nimport torch as T\nfrom rq import Queue\nimport numpy as np\n"
                   "T.load('x')\nT.load('x', weights_only=False)\nnp.load('x', allow_pickle=True)\n"
                   "Queue('q', connection=None)\npickle.loads(b'')\n")
    good = tmp_path / "good.py"
    good.write_text("import torch\nfrom rq import Queue\nfrom rq.serializers import JSONSerializer\n"
                    "torch.load('x', weights_only=True)\nQueue('q', serializer=JSONSerializer)\n")
    found = _unsafe_calls(bad)
    assert len(found) == 5, found
    assert _unsafe_calls(good) == []
