"""The dynamics_server HTTP service (DESIGN.md section 3.3) under real uvicorn on
loopback, serving an untrained tiny checkpoint: one action and a chain (equal to the
model called directly, seeded), concurrent requests batched into fewer pipeline
calls, bad input answered 4xx with a message, the bounded queue (503 +
Retry-After), reload, readiness with a missing checkpoint, metrics, settings, and
the HTTP client and the in-process implementation of the dynamics role."""

from __future__ import annotations

import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest

from orchestrator.clients import HttpDynamicsClient, ServiceError
from services.common.images import decode_image, encode_image
from services.common.schemas import ImagineRequest
from services.common.settings import DynamicsServerSettings, env_vars, load_settings
from services.dynamics_server.app import create_dynamics_app
from services.dynamics_server.model import DynamicsModel
from services.dynamics_server.service import ImagineInputError, ImagineLimits, LocalDynamics
from tests.helpers import serve_app, wait_for_http, wait_not_ready

from .conftest import scene

CONFIGURATION = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"
STEPS = 2


def settings_for(checkpoint: Path | str, **kw) -> DynamicsServerSettings:
    kw.setdefault("torch_threads", 1)
    kw.setdefault("image_max_side", 128)
    kw.setdefault("max_inference_steps", 5)
    kw.setdefault("max_actions", 4)
    return DynamicsServerSettings(port=0, checkpoint=str(checkpoint), auth_token=None, **kw)


@pytest.fixture(scope="module")
def model(tiny_checkpoint) -> DynamicsModel:
    """An independent load of checkpoint A, to compare the server against."""
    return DynamicsModel.load(tiny_checkpoint)


@pytest.fixture(scope="module")
def base_url(tiny_checkpoint):
    with serve_app(create_dynamics_app(settings_for(tiny_checkpoint))) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        yield url


@pytest.fixture(scope="module")
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=60.0) as client:
        yield client


def body(image: np.ndarray | None = None, **over) -> dict:
    out = {"image": encode_image(scene(10, 20) if image is None else image).model_dump(), "action": "pick up red",
           "num_inference_steps": STEPS, "seed": 3}
    out.update(over)
    return {k: v for k, v in out.items() if v is not None}


def post_ok(http: httpx.Client, payload: dict) -> dict:
    resp = http.post("/v1/imagine", json=payload)
    assert resp.status_code == 200, f"answered {resp.status_code}: {resp.text[:1000]}"
    return resp.json()


# --------------------------------------------------------------------------- happy paths


def test_probes(http) -> None:
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").json() == {"status": "ready"}


def test_one_action_equals_the_model_called_directly(http, model) -> None:
    image = scene(10, 20)
    out = post_ok(http, body(image, action="Pick up  RED."))
    assert out["actions"] == ["pick up red"] and out["frames"] is None
    assert out["seed"] == 3 and out["num_inference_steps"] == STEPS
    assert out["model_version"] == model.model_version and out["latency_ms"] > 0
    got = decode_image(out["image"])
    assert got.shape == image.shape
    assert np.array_equal(got, model.imagine([image], ["pick up red"], STEPS, seed=3)[0])
    assert np.array_equal(decode_image(post_ok(http, body(image, action="pick up red"))["image"]), got)
    other = decode_image(post_ok(http, body(image, seed=4))["image"])
    assert not np.array_equal(other, got)
    default_steps = post_ok(http, body(image, num_inference_steps=None, seed=None))
    assert default_steps["num_inference_steps"] == model.sampling.num_inference_steps and default_steps["seed"] == 0


def test_a_chain_feeds_each_imagined_image_to_the_next(http, model) -> None:
    image = scene(12, 24)
    actions = ["pick up red", "done", "insert red"]
    out = post_ok(http, body(image, action=None, actions=actions, seed=10))
    frames = [decode_image(f) for f in out["frames"]]
    assert len(frames) == 3 and out["actions"] == actions
    assert np.array_equal(decode_image(out["image"]), frames[-1])
    first = model.imagine([image], ["pick up red"], STEPS, seed=10)[0]
    assert np.array_equal(frames[0], first)
    assert np.array_equal(frames[1], first)  # done changes nothing
    assert np.array_equal(frames[2], model.imagine([first], ["insert red"], STEPS, seed=12)[0])  # step k: seed + k


def test_http_client_and_local_dynamics_meet_the_protocol(base_url, model) -> None:
    request = ImagineRequest(image=encode_image(scene(4, 30)), actions=["pick up red", "put down red"],
                             num_inference_steps=STEPS, seed=1)
    client = HttpDynamicsClient(base_url, retries=0)
    try:
        remote = client.imagine(request)
    finally:
        client.close()
    local = LocalDynamics(model).imagine(request)
    assert remote.actions == local.actions and remote.model_version == local.model_version
    assert [f.data for f in remote.frames] == [f.data for f in local.frames]
    with pytest.raises(ImagineInputError, match="at most 2"):
        LocalDynamics(model, ImagineLimits(max_actions=2)).imagine(
            ImagineRequest(image=request.image, actions=["done"] * 3))
    bad = HttpDynamicsClient(base_url, retries=0)
    try:
        with pytest.raises(ServiceError, match="422"):
            bad.imagine(ImagineRequest(image=request.image, action="fly"))
    finally:
        bad.close()


def test_local_dynamics_from_settings_samples_as_the_server_would(tiny_checkpoint) -> None:
    """An in-process evaluation honours REFLECTVLM_DYN_DEFAULT_INFERENCE_STEPS and the
    limits, as the server does."""
    local = LocalDynamics.from_settings(settings_for(tiny_checkpoint, default_inference_steps=1))
    answer = local.imagine(ImagineRequest(image=encode_image(scene(4, 30)), action="pick up red", seed=1))
    assert answer.num_inference_steps == 1
    with pytest.raises(ImagineInputError, match="at most 4"):
        local.imagine(ImagineRequest(image=encode_image(scene(4, 30)), actions=["done"] * 5))


# --------------------------------------------------------------------------- bad input


def _non_square(b):
    b["image"] = encode_image(np.zeros((32, 48, 3), np.uint8)).model_dump()


def _too_big(b):
    b["image"] = encode_image(np.zeros((160, 160, 3), np.uint8)).model_dump()


def _too_small(b):
    b["image"] = encode_image(np.zeros((8, 8, 3), np.uint8)).model_dump()


BAD = [
    ("non-square image", _non_square, "expected a square image"),
    ("image too large", _too_big, "16 to 128 pixels"),
    ("image too small", _too_small, "16 to 128 pixels"),
    ("declared size mismatch", lambda b: b["image"].update(width=47, height=47), "does not match"),
    ("bad base64", lambda b: b["image"].update(data="!!!"), "base64"),
    ("empty action", lambda b: b.update(action=""), "empty action"),
    ("unknown colour", lambda b: b.update(action="pick up teal"), "unknown colour 'teal'"),
    ("unknown verb", lambda b: b.update(action="fly red"), "unknown action"),
    ("no colour", lambda b: b.update(action="insert"), "names no colour"),
    ("bad chained action", lambda b: (b.pop("action"), b.update(actions=["done", "jump"])), "actions[1]"),
    ("action and actions", lambda b: b.update(actions=["done"]), "exactly one of"),
    ("neither action nor actions", lambda b: b.pop("action"), "exactly one of"),
    ("empty actions", lambda b: (b.pop("action"), b.update(actions=[])), "at least 1"),
    ("too many actions", lambda b: (b.pop("action"), b.update(actions=["done"] * 5)), "at most 4"),
    ("zero steps", lambda b: b.update(num_inference_steps=0), "greater than or equal to 1"),
    ("too many steps", lambda b: b.update(num_inference_steps=6), "expected 1 to 5"),
    ("absurd steps", lambda b: b.update(num_inference_steps=10**6), "less than or equal to 1000"),
    ("negative seed", lambda b: b.update(seed=-1), "greater than or equal to 0"),
    ("misspelt field", lambda b: b.update(acton="done"), "unknown field"),
]


@pytest.mark.parametrize("name,mutate,needle", BAD, ids=[b[0] for b in BAD])
def test_bad_input_is_a_422_that_says_why(http, name, mutate, needle) -> None:
    payload = body()
    mutate(payload)
    resp = http.post("/v1/imagine", json=payload)
    assert resp.status_code == 422, resp.text
    assert needle in resp.text, resp.text
    assert resp.json()["error"]


def test_unknown_colour_lists_the_valid_ones(http) -> None:
    detail = http.post("/v1/imagine", json=body(action="insert teal")).json()["detail"]
    assert detail["got"] == "teal" and "red" in detail["valid"] and "blue" in detail["valid"]


# --------------------------------------------------------------------------- batching, queue, metrics


class CountingModel:
    """Wraps a model: counts ``imagine`` calls and images; optionally slow."""

    def __init__(self, inner: DynamicsModel, delay: float = 0.0) -> None:
        self.inner = inner
        self.delay = delay
        self.calls: list[int] = []
        self._lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def imagine(self, images, *args, **kwargs):
        with self._lock:
            self.calls.append(len(images))
        if self.delay:
            time.sleep(self.delay)
        return self.inner.imagine(images, *args, **kwargs)


def test_concurrent_requests_are_batched_and_match_alone(tiny_checkpoint, model) -> None:
    counting = CountingModel(model, delay=0.05)
    images = [scene(4 + 3 * i, 10 + 2 * i) for i in range(6)]
    alone = [model.imagine([im], ["pick up red"], STEPS, seed=i)[0] for i, im in enumerate(images)]
    with serve_app(create_dynamics_app(settings_for(tiny_checkpoint, max_batch_size=8, max_wait_ms=200),
                                       model=counting)) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        counting.calls.clear()  # drop the warm-up
        with httpx.Client(base_url=url, timeout=60) as http:
            barrier = threading.Barrier(len(images))

            def call(i):
                barrier.wait()
                return post_ok(http, body(images[i], seed=i))

            with ThreadPoolExecutor(len(images)) as pool:
                served = list(pool.map(call, range(len(images))))
            text = http.get("/metrics").text
    print("pipeline calls for 6 concurrent requests:", counting.calls)
    assert sum(counting.calls) == 6 and len(counting.calls) < 6, counting.calls
    for out, expected in zip(served, alone, strict=True):
        assert np.abs(decode_image(out["image"]).astype(int) - expected).max() <= 2
    assert re.search(r"^reflectvlm_dyn_batch_size_count [1-9]", text, re.M), text
    assert re.search(r"^reflectvlm_dyn_imagined_images_total 6\.0$", text, re.M)
    assert re.search(rf'^reflectvlm_dyn_model_info\{{version="{re.escape(model.model_version)}"\}} 1\.0$', text, re.M)
    assert 'reflectvlm_http_requests_total{method="POST",route="/v1/imagine",status="200"}' in text
    assert "reflectvlm_vlm_" not in text


def test_full_queue_is_a_503_with_retry_after(tiny_checkpoint, model) -> None:
    slow = CountingModel(model, delay=0.5)
    settings = settings_for(tiny_checkpoint, max_batch_size=1, max_wait_ms=0, max_queue=1)
    with serve_app(create_dynamics_app(settings, model=slow)) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        with httpx.Client(base_url=url, timeout=60) as http:
            with ThreadPoolExecutor(5) as pool:
                responses = list(pool.map(lambda i: http.post("/v1/imagine", json=body(seed=i)), range(5)))
            codes = sorted(r.status_code for r in responses)
            assert 200 in codes and 503 in codes and set(codes) <= {200, 503}, codes
            refused = next(r for r in responses if r.status_code == 503)
            assert int(refused.headers["Retry-After"]) >= 1
            assert "dynamics request queue is full" in refused.json()["error"]
            assert post_ok(http, body())["image"]


# --------------------------------------------------------------------------- reload and readiness


def reloadable(checkpoint: Path | str, *roots: Path, **kw) -> DynamicsServerSettings:
    """Settings of a server without a token that may reload checkpoints under ``roots``."""
    return settings_for(checkpoint, reload_roots=[str(r) for r in roots], allow_unauthenticated_reload=True, **kw)


def test_reload_swaps_and_a_bad_path_keeps_the_old(tiny_checkpoint, tiny_checkpoint_b, model, tmp_path) -> None:
    settings = reloadable(tiny_checkpoint, tiny_checkpoint_b.parent, tmp_path)
    with serve_app(create_dynamics_app(settings, model=model)) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        with httpx.Client(base_url=url, timeout=60) as http:
            before = post_ok(http, body())
            assert before["model_version"] == model.model_version
            resp = http.post("/admin/reload", json={"checkpoint": str(tmp_path / "missing")})
            assert resp.status_code == 422 and "does not exist" in resp.text and "still serving" in resp.text
            swapped = post_ok_reload(http, tiny_checkpoint_b)
            assert swapped["previous_version"] == model.model_version
            after = post_ok(http, body())
            assert after["model_version"] == swapped["model_version"] != model.model_version
            assert after["image"]["data"] != before["image"]["data"]


def test_reload_is_disabled_without_a_token_and_kept_under_its_roots(tiny_checkpoint_b, model, tmp_path) -> None:
    body = {"checkpoint": str(tiny_checkpoint_b)}
    with serve_app(create_dynamics_app(settings_for(tiny_checkpoint_b, reload_roots=[str(tmp_path)]),
                                       model=model)) as url:
        resp = httpx.post(f"{url}/admin/reload", json=body, timeout=60)
        assert resp.status_code == 403, resp.text
        assert "REFLECTVLM_DYN_AUTH_TOKEN" in resp.text and "REFLECTVLM_DYN_ALLOW_UNAUTHENTICATED_RELOAD" in resp.text
    with serve_app(create_dynamics_app(reloadable(tiny_checkpoint_b, tmp_path), model=model)) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        outside = [str(tiny_checkpoint_b), str(tiny_checkpoint_b.parent / "missing"), "../../etc"]
        answers = [httpx.post(f"{url}/admin/reload", json={"checkpoint": c}, timeout=60) for c in outside]
        assert [a.status_code for a in answers] == [403] * 3, [a.text for a in answers]
        assert "REFLECTVLM_DYN_RELOAD_ROOTS" in answers[0].text and "exist" not in answers[1].text
        assert httpx.post(f"{url}/admin/reload", json={"checkpoint": "~g"}, timeout=60).status_code == 422


def post_ok_reload(http: httpx.Client, checkpoint: Path) -> dict:
    resp = http.post("/admin/reload", json={"checkpoint": str(checkpoint)})
    assert resp.status_code == 200, resp.text
    return resp.json()


def test_missing_checkpoint_is_not_ready_then_reload_fixes_it(tmp_path, tiny_checkpoint) -> None:
    with serve_app(create_dynamics_app(reloadable(tmp_path / "no-such-model", tiny_checkpoint.parent))) as url:
        resp = wait_not_ready(url, "does not exist")
        assert resp.status_code == 503 and "does not exist" in resp.json()["reason"], resp.text
        assert httpx.get(f"{url}/healthz").status_code == 200
        refused = httpx.post(f"{url}/v1/imagine", json=body(), timeout=30)
        assert refused.status_code == 503 and "Retry-After" in refused.headers
        fixed = httpx.post(f"{url}/admin/reload", json={"checkpoint": str(tiny_checkpoint)}, timeout=60)
        assert fixed.status_code == 200 and fixed.json()["previous_version"] is None
        assert httpx.get(f"{url}/readyz").status_code == 200


# --------------------------------------------------------------------------- settings and CLI


def test_settings_defaults_env_and_readme(monkeypatch) -> None:
    import os

    for key in list(os.environ):
        if key.upper().startswith("REFLECTVLM_DYN_"):
            monkeypatch.delenv(key)
    s = load_settings(DynamicsServerSettings)
    assert (s.port, s.checkpoint, s.max_batch_size, s.max_queue, s.max_actions, s.max_inference_steps,
            s.default_inference_steps, s.device) == (8003, "models/dynamics-default", 8, 64, 10, 100, None, "cpu")
    assert s.checkpoint_path() == Path(__file__).resolve().parents[2] / "models" / "dynamics-default"
    monkeypatch.setenv("REFLECTVLM_DYN_MAX_INFERENCE_STEPS", "7")
    assert load_settings(DynamicsServerSettings).max_inference_steps == 7
    monkeypatch.setenv("REFLECTVLM_DYN_DEFAULT_INFERENCE_STEPS", "9")
    with pytest.raises(ValueError, match="must be <= max_inference_steps"):
        load_settings(DynamicsServerSettings)
    documented = set(re.findall(r"`(REFLECTVLM_[A-Z0-9_]+)`", CONFIGURATION.read_text()))
    assert not set(env_vars(DynamicsServerSettings)) - documented, set(env_vars(DynamicsServerSettings)) - documented


def test_cli_knows_the_service() -> None:
    from orchestrator.cli import build_parser
    from orchestrator.cli.serve import service_settings

    args = build_parser().parse_args(["serve", "dynamics-server", "--port", "9003"])
    assert (args.service, args.port) == ("dynamics-server", 9003)
    assert service_settings("dynamics-server") is DynamicsServerSettings
