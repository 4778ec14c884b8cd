"""deploy/k8s as data, for the deploy tests: each overlay rendered by ``kubectl
kustomize`` (the kubectl on PATH), the objects looked up by kind and name, a container's
environment resolved through its ``envFrom`` ConfigMaps and ``secretKeyRef`` Secrets,
every object checked offline against the Kubernetes schemas bundled in
``kubernetes-validate``, and the names that tie a compose service to its objects."""

from __future__ import annotations

import shutil
import subprocess
import typing
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import kubernetes_validate
import yaml
from kubernetes_validate.utils import all_versions
from pydantic import SecretStr

from services.common.settings import env_var
from tests.deploy.compose import REPO, ComposeService

K8S_DIR = REPO / "deploy" / "k8s"
BASE_DIR = K8S_DIR / "base"
OVERLAYS = {"cpu": K8S_DIR / "overlays" / "cpu", "gpu": K8S_DIR / "overlays" / "gpu"}
# Kubernetes versions whose schemas every object must meet (bundled in kubernetes-validate,
# no network): the oldest the manifests claim (autoscaling/v2 and startupProbe are GA
# there), and a newer one (an API removed since would fail there).
SCHEMA_VERSIONS = ("1.25", "1.30")
# kustomization fields that kubectl 1.20's kustomize v2.0.3 (Debian bookworm's
# kubernetes-client) reads as well as kustomize 5: tried with both. `patches`, a
# directory under `resources` and `envs` are newer and fail there.
OLD_KUSTOMIZE_FIELDS = {"resources", "bases", "patchesStrategicMerge", "images", "configMapGenerator",
                        "secretGenerator", "namespace", "apiVersion", "kind"}


def k8s_name(compose_name: str) -> str:
    """The Kubernetes name of a compose service: ``sim_worker`` -> ``sim-worker`` (DNS-1123
    names have no underscore)."""
    return compose_name.replace("_", "-")


def kubectl() -> str | None:
    return shutil.which("kubectl")


@cache
def render(directory: Path) -> tuple[dict, ...]:
    """The objects ``kubectl kustomize directory`` prints (raises on a failed render)."""
    exe = kubectl()
    if exe is None:
        raise FileNotFoundError("kubectl is not on PATH")
    proc = subprocess.run([exe, "kustomize", str(directory)], capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"kubectl kustomize {directory} failed (exit {proc.returncode}):\n{proc.stderr}")
    return tuple(doc for doc in yaml.safe_load_all(proc.stdout) if doc)


def load_objects(path: Path) -> list[dict]:
    return [doc for doc in yaml.safe_load_all(path.read_text()) if doc]


def validate(obj: dict) -> None:
    """Raise ``kubernetes_validate.ValidationError`` unless ``obj`` meets the strict schema
    of its kind in every one of ``SCHEMA_VERSIONS``."""
    for version in SCHEMA_VERSIONS:
        kubernetes_validate.validate(obj, version, strict=True)


def bundled_schema_versions() -> set[str]:
    return {".".join(v.split(".")[:2]) for v in all_versions()}


class Objects:
    """The rendered objects of one overlay, looked up by kind and name."""

    def __init__(self, objs: typing.Iterable[dict]) -> None:
        self.all = list(objs)

    def of_kind(self, kind: str) -> dict[str, dict]:
        return {o["metadata"]["name"]: o for o in self.all if o["kind"] == kind}

    def get(self, kind: str, name: str) -> dict | None:
        return self.of_kind(kind).get(name)

    def container(self, deployment: str) -> dict:
        """The one container of a Deployment (each of ours has one)."""
        containers = self.of_kind("Deployment")[deployment]["spec"]["template"]["spec"]["containers"]
        assert len(containers) == 1, f"{deployment}: expected one container, got {[c['name'] for c in containers]}"
        return containers[0]

    def pod_spec(self, deployment: str) -> dict:
        return self.of_kind("Deployment")[deployment]["spec"]["template"]["spec"]


@dataclass(frozen=True)
class EnvSource:
    """Where one variable of a container comes from: ``value``, ``configmap`` or ``secret``
    (``ref`` names the ConfigMap or Secret, ``key`` its key); ``value`` is the text the
    process sees (a Secret's stays ``None``: the tests need not decode it)."""

    kind: str
    value: str | None = None
    ref: str | None = None
    key: str | None = None


def container_env(objects: Objects, container: dict) -> dict[str, EnvSource]:
    """The container's environment as Kubernetes builds it: ``envFrom`` in order (a later
    source wins), then ``env`` over it. Raises ``KeyError`` for a ConfigMap that is not
    rendered."""
    out: dict[str, EnvSource] = {}
    configmaps = objects.of_kind("ConfigMap")
    for source in container.get("envFrom") or []:
        ref = source.get("configMapRef")
        assert ref is not None, f"{container['name']}: envFrom {source} is not a configMapRef"
        for key, value in (configmaps[ref["name"]].get("data") or {}).items():
            out[key] = EnvSource("configmap", str(value), ref["name"], key)
    for item in container.get("env") or []:
        if "value" in item:
            out[item["name"]] = EnvSource("value", str(item["value"]))
        elif "secretKeyRef" in item.get("valueFrom", {}):
            ref = item["valueFrom"]["secretKeyRef"]
            out[item["name"]] = EnvSource("secret", None, ref["name"], ref["key"])
        else:
            out[item["name"]] = EnvSource("other")
    return out


def env_from_keys(objects: Objects, container: dict) -> list[str]:
    """Every key the container's ``envFrom`` ConfigMaps give, with repeats."""
    configmaps = objects.of_kind("ConfigMap")
    return [key for source in container.get("envFrom") or []
            for key in (configmaps[source["configMapRef"]["name"]].get("data") or {})]


def secret_vars(svc: ComposeService) -> set[str]:
    """The variables of ``svc``'s settings that are secrets (``SecretStr`` fields): the
    tokens and keys, which come from the Secret, never from a ConfigMap or a literal."""
    out = set()
    for cls in svc.settings_classes:
        for name, info in cls.model_fields.items():
            if info.annotation is SecretStr or SecretStr in typing.get_args(info.annotation):
                out.add(env_var(cls, name))
    return out


def port_number(container: dict, port: Any) -> int:
    """A probe's or a Service's ``targetPort`` (a number or a port name) as a number."""
    if isinstance(port, int):
        return port
    for p in container.get("ports") or []:
        if p.get("name") == port:
            return int(p["containerPort"])
    raise KeyError(f"{container['name']} has no port named {port!r}")


def gpu_count(container: dict, where: str) -> str | None:
    value = ((container.get("resources") or {}).get(where) or {}).get("nvidia.com/gpu")
    return None if value is None else str(value)
