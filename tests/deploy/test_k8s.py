"""deploy/k8s (a kustomize base, overlays cpu and gpu) against docker-compose.yml and
the GPU override: each overlay rendered with ``kubectl kustomize`` has a Deployment for
every compose service and a Service for every one with a port, the same images,
commands, container ports, probe paths, environment (names, values, secrets from the
Secret), volumes and GPUs; the sim workers scale by an autoscaler; every object meets
the Kubernetes schemas bundled in kubernetes-validate (offline, strict). No cluster
needed; without kubectl the rendered checks skip and the base files are still checked."""

from __future__ import annotations

import base64
import copy
import os
from collections import Counter
from urllib.parse import urlsplit

import kubernetes_validate
import pytest
import yaml

from services.common.settings import env_var
from tests.deploy.compose import (
    DEPLOYMENT_DOC,
    GPU_FILE,
    OPTIONAL_WIRING,
    WIRING_FIELDS,
    load_raw,
    services,
    settings_from_env,
    url_target,
)
from tests.deploy.k8s import (
    BASE_DIR,
    K8S_DIR,
    OLD_KUSTOMIZE_FIELDS,
    OVERLAYS,
    SCHEMA_VERSIONS,
    EnvSource,
    Objects,
    bundled_schema_versions,
    container_env,
    env_from_keys,
    gpu_count,
    k8s_name,
    kubectl,
    load_objects,
    port_number,
    render,
    secret_vars,
    validate,
)

COMPOSE = services()
GPU_OVERRIDE = services(GPU_FILE)
NO_KUBECTL = ("no kubectl on PATH: the overlays are rendered with `kubectl kustomize` "
              "(Debian: apt-get install kubernetes-client; kubectl 1.20 and newer render them)")
URL_KINDS = {"sim_urls": "sim-worker", "vlm_url": "vlm-server", "dynamics_url": "dynamics-server",
             "zero_shot_url": "vlm-server"}


@pytest.fixture(autouse=True)
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    """Settings built here see only what the test gives them."""
    for key in list(os.environ):
        if key.upper().startswith("REFLECTVLM_"):
            monkeypatch.delenv(key)


@pytest.fixture(scope="module", params=list(OVERLAYS))
def overlay(request) -> str:
    return request.param


@pytest.fixture(scope="module")
def objects(overlay) -> Objects:
    if kubectl() is None:
        pytest.skip(NO_KUBECTL)
    return Objects(render(OVERLAYS[overlay]))


def compose_image_and_env(overlay: str, name: str) -> tuple[str, dict[str, str]]:
    """What compose runs for ``name``: docker-compose.yml, with docker-compose.gpu.yml
    over it for the gpu overlay (its defaults: an empty shell environment)."""
    svc = COMPOSE[name]
    image, env = str(svc.spec.get("image")), dict(svc.environment)
    if overlay == "gpu" and name in GPU_OVERRIDE:
        env.update(GPU_OVERRIDE[name].environment)
        image = str(GPU_OVERRIDE[name].spec.get("image", image))
    return image, env


def selected_deployments(objects: Objects, service: dict) -> list[str]:
    selector = service["spec"].get("selector") or {}
    return [name for name, d in objects.of_kind("Deployment").items()
            if selector and selector.items() <= d["spec"]["template"]["metadata"]["labels"].items()]


# ------------------------------------------------------------------- schemas, offline


def test_schema_versions_are_bundled() -> None:
    missing = set(SCHEMA_VERSIONS) - bundled_schema_versions()
    assert not missing, (f"kubernetes-validate {kubernetes_validate.__version__} bundles no schemas for {missing} "
                         f"(it has {sorted(bundled_schema_versions())}); pick SCHEMA_VERSIONS from those")


@pytest.mark.parametrize("path", sorted(p.name for p in BASE_DIR.glob("*.yaml") if p.name != "kustomization.yaml"))
def test_base_files_validate_without_kubectl(path) -> None:
    """The base's objects as written (ConfigMap and Secret names before kustomize adds
    their hash): checked even where no kubectl renders the overlays."""
    objs = load_objects(BASE_DIR / path)
    assert objs, f"{path} holds no object"
    for obj in objs:
        validate(obj)


def _broken_copies(deployment: dict, hpa: dict):
    d = copy.deepcopy(deployment)
    d["spec"]["template"]["spec"]["containers"][0]["imagePullPolcy"] = "Always"
    yield "an unknown field (a typo)", d
    d = copy.deepcopy(deployment)
    d["spec"]["template"]["spec"]["containers"][0]["ports"][0]["containerPort"] = "8001"
    yield "a port as a string", d
    d = copy.deepcopy(deployment)
    del d["spec"]["selector"]
    yield "no selector", d
    h = copy.deepcopy(hpa)
    h["spec"]["metrics"][0]["resource"]["target"]["averageUtilisation"] = 70
    yield "an HPA target spelt averageUtilisation", h


def test_a_broken_object_fails_validation() -> None:
    objs = {o["kind"]: o for o in load_objects(BASE_DIR / "sim-worker.yaml")}
    deployment, hpa = objs["Deployment"], objs["HorizontalPodAutoscaler"]
    validate(deployment)
    validate(hpa)
    for what, broken in _broken_copies(deployment, hpa):
        with pytest.raises(kubernetes_validate.ValidationError):
            validate(broken)
            pytest.fail(f"a Deployment with {what} passed validation")


def test_kustomizations_use_only_what_old_kustomize_reads() -> None:
    """Tried with kubectl 1.20 (Debian bookworm's kubernetes-client, kustomize v2.0.3):
    a directory under `resources`, `patches` and generators' `envs` fail there."""
    files = sorted(K8S_DIR.rglob("kustomization.yaml"))
    assert {f.parent for f in files} == {BASE_DIR, *OVERLAYS.values()}, \
        "every kustomization under deploy/k8s is rendered here: add a new overlay to tests/deploy/k8s.py OVERLAYS"
    for path in files:
        spec = yaml.safe_load(path.read_text())
        where = path.relative_to(K8S_DIR)
        assert set(spec) <= OLD_KUSTOMIZE_FIELDS, f"{where}: {set(spec) - OLD_KUSTOMIZE_FIELDS} are newer kustomize"
        for entry in spec.get("resources") or []:
            assert (path.parent / entry).is_file(), f"{where}: resource {entry} is not a file (use `bases`)"
        for entry in spec.get("bases") or []:
            assert (path.parent / entry / "kustomization.yaml").is_file(), f"{where}: base {entry}"
        for gen in (spec.get("configMapGenerator") or []) + (spec.get("secretGenerator") or []):
            assert set(gen) <= {"name", "behavior", "env", "literals", "files"}, f"{where}: {gen}"
            if "env" in gen:
                assert (path.parent / gen["env"]).is_file(), f"{where}: {gen['env']}"


def test_every_rendered_object_validates(objects) -> None:
    failures = []
    for obj in objects.all:
        try:
            validate(obj)
        except kubernetes_validate.ValidationError as exc:
            failures.append(f"{obj['kind']}/{obj['metadata']['name']}: {exc}")
    assert not failures, "\n".join(failures)


# ------------------------------------------------------------------- one Deployment (and Service) per compose service


def test_every_compose_service_has_its_deployment_and_service(objects) -> None:
    deployments, k8s_services = objects.of_kind("Deployment"), objects.of_kind("Service")
    assert set(deployments) == {k8s_name(n) for n in COMPOSE}, "one Deployment per compose service, no other"
    with_port = {k8s_name(n) for n, s in COMPOSE.items() if s.container_port() is not None}
    assert set(k8s_services) == with_port, "a Service for every compose service that listens, no other"
    for name, service in k8s_services.items():
        assert selected_deployments(objects, service) == [name], f"Service {name} selects the wrong pods"
        assert service["spec"].get("type", "ClusterIP") == "ClusterIP", f"{name}: inside the cluster only"


@pytest.mark.parametrize("name", list(COMPOSE))
def test_command_and_image_match_compose(objects, overlay, name) -> None:
    container = objects.container(k8s_name(name))
    assert container.get("args") == COMPOSE[name].command, f"{name}: args differ from compose's command"
    assert "command" not in container, f"{name}: set `args`, not `command`, so the image's entrypoint runs"
    image, _env = compose_image_and_env(overlay, name)
    assert container["image"] == image, f"{name} ({overlay}): image {container['image']}, compose runs {image}"


@pytest.mark.parametrize("name", list(COMPOSE))
def test_ports_match_compose(objects, name) -> None:
    port = COMPOSE[name].container_port()
    container = objects.container(k8s_name(name))
    if port is None:
        assert not container.get("ports"), f"{name} listens on nothing in compose"
        return
    assert [p["containerPort"] for p in container["ports"]] == [port], name
    service = objects.get("Service", k8s_name(name))
    ports = [(p["port"], port_number(container, p.get("targetPort", p["port"]))) for p in service["spec"]["ports"]]
    assert ports == [(port, port)], f"Service {k8s_name(name)}: {ports}, compose's {name} listens on {port}"


@pytest.mark.parametrize("name", list(COMPOSE))
def test_probes_match_compose(objects, name) -> None:
    svc, container = COMPOSE[name], objects.container(k8s_name(name))
    if svc.cli_service is not None:
        ready = container["readinessProbe"]["httpGet"]
        assert ready["path"] == urlsplit(svc.healthcheck_url()).path == "/readyz", f"{name}: readiness {ready}"
        for probe in ("livenessProbe", "startupProbe"):
            live = container[probe]["httpGet"]
            assert live["path"] == "/healthz", f"{name}: {probe} {live} (alive, not ready: a loading model is alive)"
        for probe in ("readinessProbe", "livenessProbe", "startupProbe"):
            got = port_number(container, container[probe]["httpGet"]["port"])
            assert got == svc.container_port(), f"{name}: {probe} asks port {got}"
    elif svc.is_redis:
        test = svc.healthcheck_test
        assert test[0] == "CMD"
        for probe in ("readinessProbe", "livenessProbe"):
            assert container[probe]["exec"]["command"] == test[1:], f"redis {probe}: compose checks {test[1:]}"
    else:
        assert not svc.healthcheck_test and not container.get("readinessProbe"), f"{name} serves nothing to probe"


# ------------------------------------------------------------------- environment, settings, secrets


@pytest.mark.parametrize("name", list(COMPOSE))
def test_env_names_match_compose(objects, overlay, name) -> None:
    svc, container = COMPOSE[name], objects.container(k8s_name(name))
    _image, want = compose_image_and_env(overlay, name)
    env = container_env(objects, container)
    missing, extra = sorted(set(want) - set(env)), sorted(set(env) - set(want))
    assert not missing and not extra, (f"{name} ({overlay}): missing {missing}, not in compose {extra} (settings: "
                                       "deploy/k8s/base/config/*.env; wiring and tokens: the Deployment)")
    keys = env_from_keys(objects, container) + [e["name"] for e in container.get("env") or []]
    repeated = sorted(k for k, n in Counter(keys).items() if n > 1)
    assert not repeated, f"{name}: {repeated} are set twice (which one wins is not obvious)"
    secrets = secret_vars(svc)
    for var, source in env.items():
        if var in secrets:
            assert source.kind == "secret", f"{name}: {var} is a secret; take it from the Secret (secretKeyRef)"
        else:
            assert source.kind in ("value", "configmap"), f"{name}: {var} comes from {source}"


@pytest.mark.parametrize("name", [n for n, s in COMPOSE.items() if s.is_app])
def test_settings_values_match_compose(objects, overlay, name) -> None:
    """Settings: in a ConfigMap, with compose's default (GPU override included); wiring
    (HOST, PORT, the URLs): written out in the Deployment."""
    svc, container = COMPOSE[name], objects.container(k8s_name(name))
    _image, want = compose_image_and_env(overlay, name)
    env = container_env(objects, container)
    fields = {env_var(cls, f): f for cls in svc.settings_classes for f in cls.model_fields}
    secrets = secret_vars(svc)
    for var, value in want.items():
        if var in secrets:
            continue
        source, field = env[var], fields.get(var)
        if field in WIRING_FIELDS and var not in OPTIONAL_WIRING:
            assert source.kind == "value", f"{name}: {var} wires the stack; write it out in the Deployment"
            if field in ("host", "port"):
                assert source.value == value, f"{name}: {var}={source.value!r}, compose has {value!r}"
            continue  # the URLs name Kubernetes Services: test_urls_point_at_the_services
        assert source.kind == "configmap", f"{name}: {var} is a setting; keep it in the service's ConfigMap"
        assert source.value == value, f"{name} ({overlay}): {var}={source.value!r}, compose's default is {value!r}"


def test_model_servers_run_where_their_overlay_says(objects, overlay) -> None:
    for name in ("vlm_server", "dynamics_server"):
        env = container_env(objects, objects.container(k8s_name(name)))
        values = {var: s.value for var, s in env.items() if s.kind != "secret"}
        settings = settings_from_env(COMPOSE[name].settings_class, values)
        assert settings.device == ("cuda" if overlay == "gpu" else "cpu"), f"{name} ({overlay}): {settings.device}"
        if name == "vlm_server":
            assert settings.dtype == ("float16" if overlay == "gpu" else "float32")


def test_urls_point_at_the_services(objects) -> None:
    k8s_services = objects.of_kind("Service")
    by_k8s_name = {k8s_name(n): s for n, s in COMPOSE.items()}
    checked = []
    for name, svc in COMPOSE.items():
        if not svc.is_app:
            continue
        env = container_env(objects, objects.container(k8s_name(name)))
        for cls in svc.settings_classes:
            fields = {env_var(cls, f): f for f in cls.model_fields}
            for var, source in env.items():
                field = fields.get(var)
                if field is None or not source.value or not (field == "redis_url" or field in URL_KINDS):
                    continue
                urls = getattr(settings_from_env(cls, {var: source.value}), field)
                for url in urls if isinstance(urls, list) else [urls]:
                    host, port = url_target(url)
                    assert host in k8s_services, f"{name}: {var}={url} names no Service ({sorted(k8s_services)})"
                    service = k8s_services[host]
                    assert port in [p["port"] for p in service["spec"]["ports"]], f"{name}: {var}={url}"
                    [target] = selected_deployments(objects, service)
                    if field == "redis_url":
                        assert by_k8s_name[target].is_redis, f"{name}: {var}={url} is not Redis"
                    else:
                        assert by_k8s_name[target].cli_service == URL_KINDS[field], f"{name}: {var}={url}"
                    checked.append(var)
    assert {"REFLECTVLM_ORCH_SIM_URLS", "REFLECTVLM_ORCH_VLM_URL", "REFLECTVLM_ORCH_DYNAMICS_URL",
            "REFLECTVLM_ORCH_REDIS_URL", "REFLECTVLM_WORKER_REDIS_URL", "REFLECTVLM_WORKER_SIM_URLS"} <= set(checked)


def test_orchestrator_and_workers_share_one_queue(objects) -> None:
    orch = container_env(objects, objects.container("orchestrator"))
    worker = container_env(objects, objects.container("dagger-worker"))
    shared = {k: v for k, v in worker.items() if k.startswith("REFLECTVLM_WORKER_")}
    assert shared and all(orch.get(k) == v for k, v in shared.items()), \
        "the orchestrator enqueues with the same REFLECTVLM_WORKER_* the workers pull with"


def test_the_secret_holds_every_key_the_deployments_reference(objects) -> None:
    secrets = objects.of_kind("Secret")
    refs = {(s.ref, s.key) for d in objects.of_kind("Deployment").values()
            for c in d["spec"]["template"]["spec"]["containers"]
            for s in container_env(objects, c).values() if s.kind == "secret"}
    assert ("token" in {key for _, key in refs}), "no Deployment takes the services' token from the Secret"
    for name, key in sorted(refs):
        assert name in secrets, f"secretKeyRef names Secret {name}, which is not rendered ({sorted(secrets)})"
        data = {**(secrets[name].get("data") or {}), **(secrets[name].get("stringData") or {})}
        assert key in data, f"Secret {name} has no key {key} (it has {sorted(data)})"
    for name, secret in secrets.items():  # the shipped tokens are empty: none is in git
        assert all(v == "" for v in (secret.get("data") or {}).values()), f"Secret {name} ships a value"


def test_a_site_overlay_sets_the_tokens(tmp_path) -> None:
    """The recipe of docs/deployment.md: an overlay of your own, outside the checkout,
    merges the tokens into the Secret; every reference follows its new name."""
    if kubectl() is None:
        pytest.skip(NO_KUBECTL)
    (tmp_path / "token").write_text("service-secret")
    (tmp_path / "api-token").write_text("api-secret")
    (tmp_path / "kustomization.yaml").write_text(yaml.safe_dump({
        "bases": [os.path.relpath(OVERLAYS["gpu"], tmp_path)],
        "secretGenerator": [{"name": "reflectvlm-auth", "behavior": "merge", "files": ["token", "api-token"]}],
        "images": [{"name": "reflectvlm", "newName": "registry.example.com/ml/reflectvlm"}],
    }))
    site = Objects(render(tmp_path))
    [(name, secret)] = site.of_kind("Secret").items()
    decoded = {k: base64.b64decode(v).decode() for k, v in secret["data"].items()}
    assert decoded == {"token": "service-secret", "api-token": "api-secret", "state-key": ""}
    refs = {s.ref for d in site.of_kind("Deployment").values() for c in d["spec"]["template"]["spec"]["containers"]
            for s in container_env(site, c).values() if s.kind == "secret"}
    assert refs == {name}
    images = {d: site.container(d)["image"] for d in site.of_kind("Deployment")}
    assert images["vlm-server"] == "registry.example.com/ml/reflectvlm:gpu"
    assert images["sim-worker"] == "registry.example.com/ml/reflectvlm:cpu"


# ------------------------------------------------------------------- GPUs, scaling, resources, volumes


def test_gpus_only_for_the_model_servers_of_the_gpu_overlay(objects, overlay) -> None:
    gpu_services = set(load_raw(GPU_FILE)["services"])
    devices = load_raw(GPU_FILE)["x-gpu"]["deploy"]["resources"]["reservations"]["devices"]
    count = str(devices[0]["count"])
    for name in COMPOSE:
        container = objects.container(k8s_name(name))
        got = (gpu_count(container, "requests"), gpu_count(container, "limits"))
        if overlay == "gpu" and name in gpu_services:
            assert got == (count, count), f"{name}: nvidia.com/gpu {got}, compose reserves {count}"
        else:
            assert got == (None, None), f"{name} ({overlay}) asks for a GPU"


def test_the_autoscaler_scales_the_sim_workers(objects) -> None:
    hpas = objects.of_kind("HorizontalPodAutoscaler")
    assert list(hpas) == [k8s_name("sim_worker")], f"one autoscaler, for the sim workers: {list(hpas)}"
    hpa = hpas[k8s_name("sim_worker")]
    assert hpa["apiVersion"] == "autoscaling/v2"
    ref = hpa["spec"]["scaleTargetRef"]
    assert ref == {"apiVersion": "apps/v1", "kind": "Deployment", "name": k8s_name("sim_worker")}
    deployment = objects.get("Deployment", ref["name"])
    assert deployment is not None and "replicas" not in deployment["spec"], \
        "leave the sim workers' replicas to the autoscaler (kubectl apply would reset them)"
    [metric] = hpa["spec"]["metrics"]
    assert metric["type"] == "Resource" and metric["resource"]["name"] == "cpu"
    assert metric["resource"]["target"]["type"] == "Utilization"
    compose_replicas = int(COMPOSE["sim_worker"].spec["deploy"]["replicas"])
    assert hpa["spec"]["minReplicas"] >= compose_replicas, "at least compose's sim_worker replicas"
    assert hpa["spec"]["maxReplicas"] > hpa["spec"]["minReplicas"]
    assert objects.container(ref["name"])["resources"]["requests"]["cpu"], "utilisation is of the CPU request"


@pytest.mark.parametrize("name", list(COMPOSE))
def test_requests_and_memory_limits(objects, name) -> None:
    resources = objects.container(k8s_name(name)).get("resources") or {}
    requests, limits = resources.get("requests") or {}, resources.get("limits") or {}
    assert {"cpu", "memory"} <= set(requests), f"{name}: requests {requests}"
    assert "memory" in limits, f"{name}: no memory limit"


@pytest.mark.parametrize("name", list(COMPOSE))
def test_volumes_match_compose(objects, name) -> None:
    want = {}
    for spec in COMPOSE[name].spec.get("volumes") or []:
        parts = str(spec).split(":")
        want[parts[1]] = len(parts) > 2 and "ro" in parts[2].split(",")
    container, pod = objects.container(k8s_name(name)), objects.pod_spec(k8s_name(name))
    got = {m["mountPath"]: bool(m.get("readOnly", False)) for m in container.get("volumeMounts") or []}
    assert got == want, f"{name}: mounts {got} (path: read-only), compose mounts {want}"
    claims = objects.of_kind("PersistentVolumeClaim")
    volumes = {v["name"]: v for v in pod.get("volumes") or []}
    for mount in container.get("volumeMounts") or []:
        claim = volumes[mount["name"]].get("persistentVolumeClaim")
        assert claim and claim["claimName"] in claims, f"{name}: {mount['mountPath']} is on no rendered claim"


@pytest.mark.parametrize("name", list(COMPOSE))
def test_pods_run_as_compose_runs_the_containers(objects, name) -> None:
    svc, pod = COMPOSE[name], objects.pod_spec(k8s_name(name))
    assert pod.get("enableServiceLinks") is False, \
        f"{name}: enableServiceLinks: false (no injected <SERVICE>_PORT=tcp://... beside the settings)"
    if "user" in svc.spec:  # 1000:1000
        uid, gid = (int(x) for x in str(svc.spec["user"]).split(":"))
        ctx = pod.get("securityContext") or {}
        assert (ctx.get("runAsUser"), ctx.get("runAsGroup")) == (uid, gid), f"{name}: runs as {ctx}"
    if svc.spec.get("init"):  # compose's init reaps children; here the pod's pause process does
        assert pod.get("shareProcessNamespace") is True, name
    if "stop_grace_period" in svc.spec:
        assert pod.get("terminationGracePeriodSeconds") == int(str(svc.spec["stop_grace_period"]).rstrip("s"))


def test_deployment_doc_has_the_kubernetes_section() -> None:
    text = DEPLOYMENT_DOC.read_text()
    assert "## Kubernetes" in text
    for needle in ("kubectl kustomize deploy/k8s/overlays/cpu", "-k deploy/k8s/overlays/",
                   "nvidia.com/gpu", "reflectvlm-auth", "ReadWriteMany"):
        assert needle in text, f"docs/deployment.md, Kubernetes: mention {needle}"


def test_env_source_helper_sees_what_kubernetes_sees() -> None:
    """container_env (what every environment check above relies on): ``env`` wins over
    ``envFrom``, a later ConfigMap over an earlier one."""
    objs = Objects([
        {"kind": "ConfigMap", "metadata": {"name": "a"}, "data": {"X": "1", "Y": "1"}},
        {"kind": "ConfigMap", "metadata": {"name": "b"}, "data": {"Y": "2"}},
    ])
    container = {"name": "c", "envFrom": [{"configMapRef": {"name": "a"}}, {"configMapRef": {"name": "b"}}],
                 "env": [{"name": "X", "value": "0"},
                         {"name": "T", "valueFrom": {"secretKeyRef": {"name": "s", "key": "token"}}}]}
    env = container_env(objs, container)
    assert env == {"X": EnvSource("value", "0"), "Y": EnvSource("configmap", "2", "b", "Y"),
                   "T": EnvSource("secret", None, "s", "token")}
    assert sorted(env_from_keys(objs, container)) == ["X", "Y", "Y"]
