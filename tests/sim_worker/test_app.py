"""The sim_worker HTTP service (DESIGN.md section 3.1) under real uvicorn on loopback.

One server for the module. Covers the happy paths of every route, the contract of a
spent step (``executed: false``), and that every kind of bad input is a 422 that says
what was expected, after which the service still answers a valid step.
"""

from __future__ import annotations

import base64
import copy
import json
import os
import struct
import threading
import time
from concurrent.futures import ThreadPoolExecutor

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from services.common.actions import COLORS, VERBS  # noqa: E402
from services.common.images import decode_image  # noqa: E402
from services.common.settings import SimWorkerSettings  # noqa: E402
from services.sim_worker.app import create_sim_app  # noqa: E402
from services.sim_worker.assembly.state import MAGIC, decode_state, text_to_token, token_to_text  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402
from tests.helpers import serve_app, wait_for_http  # noqa: E402

TASK = {"seed": 3}  # a small board (2 pieces): quick resets and steps
OTHER_TASK = {"seed": 5}
MAX_IMAGE = 512  # this module's server limit, below the schema's 1024


# --------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def base_url():
    settings = SimWorkerSettings(port=0, default_image_size=224, max_image_size=MAX_IMAGE, auth_token=None)
    with serve_app(create_sim_app(settings)) as url:
        yield url


@pytest.fixture(scope="module")
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=60.0) as client:
        yield client


def post_ok(http: httpx.Client, path: str, body: dict) -> dict:
    resp = http.post(path, json=body)
    assert resp.status_code == 200, f"{path} answered {resp.status_code}: {resp.text[:1000]}"
    return resp.json()


@pytest.fixture(scope="module")
def reset(http) -> dict:
    return post_ok(http, "/v1/reset", {"task": TASK, "init_seed": 0})


@pytest.fixture(scope="module")
def expert0(http, reset) -> dict:
    return post_ok(http, "/v1/expert", {"task": TASK, "state": reset["state"]})


def pixels(payload: dict, size: tuple[int, int] | None = None) -> np.ndarray:
    return decode_image(payload, expected_size=size)


def state_of(token: str):
    return decode_state(text_to_token(token))


def assert_still_serves(http: httpx.Client, reset: dict, expert0: dict) -> None:
    out = post_ok(http, "/v1/step", {"task": TASK, "state": reset["state"], "action": expert0["action"]})
    assert out["executed"] is True


# --------------------------------------------------------------------------- happy paths


def test_reset_returns_state_images_colours_pieces(reset):
    assert set(reset) >= {"state", "goal_image", "image", "colors", "pieces", "info"}
    state = state_of(reset["state"])
    assert state.step == 0 and state.held == -1 and state.init_seed == 0
    for key in ("goal_image", "image"):
        payload = reset[key]
        assert payload["format"] == "png"
        assert (payload["width"], payload["height"]) == (224, 224)
        assert base64.b64decode(payload["data"]).startswith(b"\x89PNG\r\n\x1a\n")
        assert pixels(payload, (224, 224)).shape == (224, 224, 3)
    # Some pieces start off the board, so the goal differs from the start.
    assert not np.array_equal(pixels(reset["goal_image"]), pixels(reset["image"]))
    colors = reset["colors"]
    assert len(colors) >= 2 and len(set(colors)) == len(colors)
    assert all(c in COLORS for c in colors)
    assert [p["color"] for p in reset["pieces"]] == colors
    assert all(p["kind"] for p in reset["pieces"])
    assert reset["info"]["step"] == 0 and reset["info"]["holding"] is None


@pytest.mark.parametrize(("image_size", "wh"), [(64, (64, 64)), ([96, 48], (96, 48))])
def test_reset_honours_image_size(http, image_size, wh):
    out = post_ok(http, "/v1/reset", {"task": TASK, "init_seed": 0, "image_size": image_size})
    for key in ("goal_image", "image"):
        assert (out[key]["width"], out[key]["height"]) == wh
        assert pixels(out[key], wh).shape == (wh[1], wh[0], 3)


def test_expert_action_is_acceptable_and_step_advances(http, reset, expert0):
    assert expert0["action"] in expert0["acceptable"]
    assert set(expert0["piece_status"]) == set(reset["colors"])
    assert expert0["task_status"]
    out = post_ok(http, "/v1/step", {"task": TASK, "state": reset["state"], "action": expert0["action"]})
    assert out["executed"] is True
    assert out["reason"] is None
    assert out["success"] is False
    assert out["info"]["step"] == 1
    assert state_of(out["state"]).step == 1
    assert out["state"] != reset["state"]
    assert (out["image"]["width"], out["image"]["height"]) == (224, 224)
    assert not np.array_equal(pixels(out["image"]), pixels(reset["image"]))
    if expert0["action"].startswith("pick up "):
        assert out["info"]["holding"] == expert0["action"].removeprefix("pick up ")


def test_insert_with_empty_hand_spends_the_step_and_moves_nothing(http, reset):
    before = state_of(reset["state"])
    assert before.held == -1
    color = reset["colors"][0]
    resp = http.post("/v1/step", json={"task": TASK, "state": reset["state"], "action": f"insert {color}"})
    assert resp.status_code == 200, resp.text
    out = resp.json()
    assert out["executed"] is False
    assert isinstance(out["reason"], str) and out["reason"]
    assert "empty" in out["reason"].lower()
    after = state_of(out["state"])
    assert after.step == before.step + 1 == out["info"]["step"]
    assert after.held == -1
    np.testing.assert_array_equal(after.physics, before.physics)
    np.testing.assert_array_equal(pixels(out["image"]), pixels(reset["image"]))


def test_rollout_returns_per_action_outcomes_and_frames(http, reset, expert0):
    first = expert0["action"]
    s1 = post_ok(http, "/v1/step", {"task": TASK, "state": reset["state"], "action": first})
    second = post_ok(http, "/v1/expert", {"task": TASK, "state": s1["state"]})["action"]
    s2 = post_ok(http, "/v1/step", {"task": TASK, "state": s1["state"], "action": second})
    assert s2["info"]["holding"] is None, "the plan below needs an empty hand after two expert steps"
    third = f"insert {reset['colors'][0]}"  # empty hand: spent, not executed
    resp = http.post(
        "/v1/rollout",
        json={"task": TASK, "state": reset["state"], "actions": [first, second, third], "return_frames": True},
    )
    assert resp.status_code == 200, f"rollout answered {resp.status_code}: {resp.text[:500]}"
    out = resp.json()
    assert out["executed"] == [True, True, False]
    assert out["reasons"][:2] == [None, None]
    assert isinstance(out["reasons"][2], str) and out["reasons"][2]
    assert len(out["frames"]) == 3
    for frame in out["frames"]:
        assert (frame["width"], frame["height"]) == (224, 224)
    assert out["image"]["data"] == out["frames"][-1]["data"]
    assert state_of(out["state"]).step == 3
    assert out["info"]["step"] == 3

    no_frames = post_ok(http, "/v1/rollout", {"task": TASK, "state": reset["state"], "actions": [first, second, third]})
    assert no_frames["frames"] is None
    assert no_frames["executed"] == [True, True, False]
    assert no_frames["state"] == out["state"]


def test_describe_lists_edges_as_colour_pairs(http, reset):
    out = post_ok(http, "/v1/describe", {"task": TASK})
    assert out["colors"] == reset["colors"]
    assert out["seed"] == TASK["seed"]
    assert [p["color"] for p in out["pieces"]] == out["colors"]
    assert out["edges"], "this board has a dependency edge"
    for edge in out["edges"]:
        assert isinstance(edge, list) and len(edge) == 2
        a, b = edge
        assert a in out["colors"] and b in out["colors"] and a != b
    assert len(out["board_size"]) == 3
    assert out["depth"] >= 1


def test_describe_evaluation_board(http):
    out = post_ok(http, "/v1/describe", {"task": {"seed": 1000005}})
    assert len(out["colors"]) == 5
    assert all(len(e) == 2 and set(e) <= set(out["colors"]) for e in out["edges"])


# --------------------------------------------------------------------------- bad input


def _truncated_token(state: str) -> str:
    blob = text_to_token(state)
    return token_to_text(blob[: len(blob) - 100])


def _text_cut_token(state: str) -> str:
    return state[: (len(state) // 2) // 4 * 4]


def _step(state_fn=None, action: str | None = None, **extra):
    def build(reset: dict, expert0: dict) -> dict:
        body = {
            "task": TASK,
            "state": reset["state"] if state_fn is None else state_fn(reset["state"]),
            "action": expert0["action"] if action is None else action,
        }
        body.update(extra)
        return body

    return build


def _missing(key: str):
    def build(reset: dict, expert0: dict) -> dict:
        body = _step()(reset, expert0)
        del body[key]
        return body

    return build


def _not_on_board(reset: dict, expert0: dict) -> dict:
    color = next(c for c in COLORS if c not in reset["colors"])
    return {"task": TASK, "state": reset["state"], "action": f"pick up {color}"}


# (name, path, body builder, what the error must say)
BAD_INPUTS = [
    ("state-not-base64", "/v1/step", _step(lambda s: "this is not base64!!"), ["base64"]),
    ("state-base64-of-garbage", "/v1/step", _step(lambda s: token_to_text(b"garbage bytes here")), ["magic"]),
    ("state-truncated-bytes", "/v1/step", _step(_truncated_token), ["truncated"]),
    ("state-truncated-text", "/v1/step", _step(_text_cut_token), ["state token"]),
    ("state-pickle", "/v1/step", _step(lambda s: token_to_text(b"\x80\x04\x95" + b"\x00" * 20)), ["magic"]),
    ("unknown-colour", "/v1/step", _step(action="pick up silver"), ["silver"]),
    ("colour-not-on-board", "/v1/step", _not_on_board, []),
    ("unknown-verb", "/v1/step", _step(action="grab red"), list(VERBS) + ["done"]),
    ("missing-action", "/v1/step", _missing("action"), ["body.action", "field required"]),
    ("missing-task", "/v1/step", _missing("task"), ["body.task", "field required"]),
    ("extra-field", "/v1/step", _step(bogus=1), ["body.bogus", "unknown field"]),
    ("image-size-over-schema", "/v1/step", _step(image_size=5000), ["image_size", "1024"]),
    ("image-size-over-worker-limit", "/v1/step", _step(image_size=MAX_IMAGE + 16), ["image_size", str(MAX_IMAGE)]),
    (
        "negative-init-seed",
        "/v1/reset",
        lambda r, e: {"task": TASK, "init_seed": -1},
        ["body.init_seed", "greater than or equal to 0"],
    ),
    (
        "rollout-empty-actions",
        "/v1/rollout",
        lambda r, e: {"task": TASK, "state": r["state"], "actions": []},
        ["body.actions", "at least 1"],
    ),
    ("expert-bad-state", "/v1/expert", lambda r, e: {"task": TASK, "state": "@@@@"}, ["base64"]),
    (
        "rollout-unknown-colour",
        "/v1/rollout",
        lambda r, e: {"task": TASK, "state": r["state"], "actions": [e["action"], "pick up silver"]},
        ["silver"],
    ),
]


@pytest.mark.parametrize(("path", "build", "expected"), [b[1:] for b in BAD_INPUTS], ids=[b[0] for b in BAD_INPUTS])
def test_bad_input_is_422_saying_what_was_expected(http, reset, expert0, path, build, expected):
    resp = http.post(path, json=build(reset, expert0))
    assert resp.status_code == 422, f"{resp.status_code}: {resp.text[:500]}"
    body = resp.json()
    assert isinstance(body.get("error"), str) and body["error"]
    text = json.dumps(body)
    for needle in expected:
        assert needle in text, f"{needle!r} not in {text[:800]}"
    assert_still_serves(http, reset, expert0)


def test_unknown_colour_lists_the_board_colours(http, reset, expert0):
    resp = http.post("/v1/step", json={"task": TASK, "state": reset["state"], "action": "pick up silver"})
    assert resp.status_code == 422, resp.text
    body = resp.json()
    for color in reset["colors"]:
        assert color in body["error"]
    assert body["detail"]["valid"] == reset["colors"]
    assert body["detail"]["got"] == "silver"
    assert_still_serves(http, reset, expert0)


def test_palette_colour_not_on_this_board_is_422(http, reset, expert0):
    color = next(c for c in COLORS if c not in reset["colors"])
    resp = http.post("/v1/step", json={"task": TASK, "state": reset["state"], "action": f"insert {color}"})
    assert resp.status_code == 422, resp.text
    body = resp.json()
    assert color in body["error"]
    assert body["detail"]["valid"] == reset["colors"]
    assert_still_serves(http, reset, expert0)


def test_unknown_verb_lists_the_valid_verbs(http, reset, expert0):
    resp = http.post("/v1/step", json={"task": TASK, "state": reset["state"], "action": "grab red"})
    assert resp.status_code == 422, resp.text
    body = resp.json()
    for verb in (*VERBS, "done"):
        assert verb in body["error"]
        assert verb in body["detail"]["valid"]
    assert_still_serves(http, reset, expert0)


def test_token_from_another_task_is_422(http, reset, expert0):
    other = post_ok(http, "/v1/reset", {"task": OTHER_TASK, "init_seed": 0})
    # Task A's token with task B's spec, and the other way round.
    for task, state in ((OTHER_TASK, reset["state"]), (TASK, other["state"])):
        resp = http.post("/v1/step", json={"task": task, "state": state, "action": "done"})
        assert resp.status_code == 422, resp.text
        assert "belongs to task" in resp.json()["error"]
        assert "same task spec" in resp.json()["error"]
    # Same board seed, different physics options: still another task.
    resp = http.post("/v1/expert", json={"task": {**TASK, "failure_rate": 0.5}, "state": reset["state"]})
    assert resp.status_code == 422, resp.text
    assert "belongs to task" in resp.json()["error"]
    assert_still_serves(http, reset, expert0)


def _split(blob: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack_from("<I", blob, len(MAGIC))
    start = len(MAGIC) + 4
    return json.loads(blob[start : start + n]), blob[start + n :]


def _join(header: dict, body: bytes) -> bytes:
    head = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    return MAGIC + struct.pack("<I", len(head)) + head + body


def _tamper_rng(header: dict, body: bytes) -> bytes:
    header = copy.deepcopy(header)
    header["rng"]["uinteger"] = 2**40  # does not fit PCG64's uint32 buffer
    return _join(header, body)


def _tamper_physics(header: dict, body: bytes) -> bytes:
    return _join(header, np.full(len(body) // 8, np.nan).astype("<f8").tobytes())


def _tamper_held(header: dict, body: bytes) -> bytes:
    return _join({**header, "held": 99}, body)


@pytest.mark.parametrize("tamper", [_tamper_held, _tamper_rng, _tamper_physics], ids=["held", "rng", "physics-nan"])
def test_tampered_token_of_this_task_is_422_not_500(http, reset, expert0, tamper):
    """A token that carries this task's fingerprint but values that do not fit it."""
    header, body = _split(text_to_token(reset["state"]))
    state = token_to_text(tamper(header, body))
    resp = http.post("/v1/step", json={"task": TASK, "state": state, "action": expert0["action"]})
    assert resp.status_code == 422, f"{resp.status_code}: {resp.text[:500]}"
    assert resp.json()["error"]
    assert_still_serves(http, reset, expert0)


def test_invalid_json_body_is_422(http, reset, expert0):
    resp = http.post("/v1/step", content=b"{not json", headers={"content-type": "application/json"})
    assert resp.status_code == 422, resp.text
    assert "invalid JSON" in resp.text
    assert_still_serves(http, reset, expert0)


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity"])
def test_non_finite_number_is_a_422_not_a_500(http, reset, expert0, literal):
    body = '{"task": {"seed": 1, "failure_rate": LITERAL}}'.replace("LITERAL", literal)
    resp = http.post("/v1/describe", content=body, headers={"content-type": "application/json"})
    assert resp.status_code == 422, f"{resp.status_code}: {resp.text[:500]}"
    (item,) = resp.json()["detail"]
    assert item["field"] == "body.task.failure_rate" and item["got"] == literal, item
    assert_still_serves(http, reset, expert0)


@pytest.mark.parametrize("path", ["/v1/describe", "/v1/reset", "/v1/step", "/v1/expert", "/v1/rollout"])
def test_unsupported_generator_version_is_a_422_listing_the_supported(http, reset, expert0, path):
    from services.sim_worker.assembly.generator import SUPPORTED_GENERATOR_VERSIONS

    task = {**TASK, "generator_version": 2}
    body = {"describe": {"task": task}, "reset": {"task": task, "init_seed": 0},
            "step": {"task": task, "state": reset["state"], "action": expert0["action"]},
            "expert": {"task": task, "state": reset["state"]},
            "rollout": {"task": task, "state": reset["state"], "actions": [expert0["action"]]}}[path.rsplit("/", 1)[1]]
    resp = http.post(path, json=body)
    assert resp.status_code == 422, f"{resp.status_code}: {resp.text[:500]}"
    (item,) = resp.json()["detail"]
    supported = ", ".join(str(v) for v in SUPPORTED_GENERATOR_VERSIONS)
    assert item["field"] == "body.task.generator_version" and item["got"] == 2
    assert f"supported: {supported}" in item["message"], item
    assert_still_serves(http, reset, expert0)


def test_init_seed_is_bounded_so_every_reset_token_steps(http):
    from services.sim_worker.assembly.state import MAX_SEED

    top = post_ok(http, "/v1/reset", {"task": TASK, "init_seed": MAX_SEED, "image_size": 32})
    actions = post_ok(http, "/v1/expert", {"task": TASK, "state": top["state"]})
    post_ok(http, "/v1/step", {"task": TASK, "state": top["state"], "action": actions["action"], "image_size": 32})
    for init_seed in (MAX_SEED + 1, 2**64):
        resp = http.post("/v1/reset", json={"task": TASK, "init_seed": init_seed, "image_size": 32})
        assert resp.status_code == 422, f"init_seed {init_seed}: {resp.status_code} {resp.text[:300]}"
        assert resp.json()["detail"][0]["field"] == "body.init_seed"
        assert str(MAX_SEED) in resp.json()["detail"][0]["message"]
    resp = http.post("/v1/describe", json={"task": {"seed": MAX_SEED + 1}})
    assert resp.status_code == 422 and resp.json()["detail"][0]["field"] == "body.task.seed", resp.text


# --------------------------------------------------------------------------- probes and metrics


class BlockingSimulator(Simulator):
    """A real simulator whose ``describe`` waits until released, so simulation calls
    pile up as under a heavy load."""

    def __init__(self) -> None:
        super().__init__(cache_size=1)
        self.entered = threading.Event()
        self.release = threading.Event()

    def _describe(self, task):
        self.entered.set()
        self.release.wait(60)
        return super()._describe(task)


def _probe(url: str) -> tuple[int | None, float]:
    started = time.perf_counter()
    try:
        status = httpx.get(url, timeout=3).status_code
    except httpx.TimeoutException:
        status = None
    return status, time.perf_counter() - started


def test_probes_answer_at_once_while_every_simulation_call_waits():
    """A worker busy with more simulation calls than it has threads still answers
    /healthz and /readyz at once (a loaded worker must not fail its health check)."""
    sim = BlockingSimulator()
    clients = 48  # more than the default thread pool of sync routes (40)
    settings = SimWorkerSettings(port=0, auth_token=None)
    with serve_app(create_sim_app(settings, simulator=sim)) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        with ThreadPoolExecutor(clients) as pool:
            calls = [pool.submit(httpx.post, f"{url}/v1/describe", json={"task": TASK}, timeout=120)
                     for _ in range(clients)]
            try:
                assert sim.entered.wait(30)
                time.sleep(1.0)  # every call reaches the server and waits for the simulator
                probes = {path: _probe(f"{url}{path}") for path in ("/healthz", "/readyz", "/metrics")}
            finally:
                sim.release.set()
            codes = [call.result().status_code for call in calls]
    print("probes while the simulator is busy (status, seconds):", probes)
    for path, (status, seconds) in probes.items():
        assert status == 200 and seconds < 0.5, (path, status, seconds)
    assert codes == [200] * clients




def test_probes(http):
    assert http.get("/healthz").status_code == 200
    assert http.get("/healthz").json() == {"status": "ok"}
    resp = http.get("/readyz")
    assert resp.status_code == 200 and resp.json()["status"] == "ready"


def test_metrics_has_primitive_histogram_after_a_step(http, reset, expert0):
    assert_still_serves(http, reset, expert0)
    resp = http.get("/metrics")
    assert resp.status_code == 200
    families = {f.name: f for f in text_string_to_metric_families(resp.text)}
    hist = families.get("reflectvlm_sim_primitive_seconds")
    assert hist is not None, sorted(families)
    assert hist.type == "histogram"
    verb = expert0["action"].rsplit(" ", 1)[0]
    counts = [s for s in hist.samples if s.name.endswith("_count") and s.labels.get("verb") == verb]
    assert counts and counts[0].value >= 1
    buckets = [s for s in hist.samples if s.name.endswith("_bucket") and s.labels.get("verb") == verb]
    assert any(s.labels["le"] == "+Inf" and s.value >= 1 for s in buckets)
    assert "reflectvlm_http_requests" in families


def test_a_worker_with_a_state_key_signs_its_tokens_and_refuses_an_edited_one() -> None:
    from fastapi.testclient import TestClient

    from services.sim_worker.assembly.state import decode_state, encode_state, text_to_token, token_to_text

    settings = SimWorkerSettings(port=0, state_key="fleet-key", default_image_size=32)
    with TestClient(create_sim_app(settings)) as client:
        reset = client.post("/v1/reset", json={"task": {"seed": 3}, "init_seed": 0}).json()
        assert "." in reset["state"]
        step = client.post("/v1/step", json={"task": {"seed": 3}, "state": reset["state"], "action": "done"})
        assert step.status_code == 200, step.text
        body, _, signature = reset["state"].partition(".")
        edited = decode_state(text_to_token(body))
        edited.physics[0] = 1e300
        forged = f"{token_to_text(encode_state(edited))}.{signature}"
        refused = client.post("/v1/step", json={"task": {"seed": 3}, "state": forged, "action": "done"})
        assert refused.status_code == 422 and "signature does not match" in refused.text
        unsigned = client.post("/v1/step", json={"task": {"seed": 3}, "state": body, "action": "done"})
        assert unsigned.status_code == 422 and "not signed" in unsigned.text
