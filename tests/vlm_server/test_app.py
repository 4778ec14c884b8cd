"""The vlm_server HTTP service (DESIGN.md section 3.2) under real uvicorn on loopback,
serving an untrained tiny checkpoint (constrained decoding still gives legal actions).

Covers propose/reflect (legal, sorted, top_k, equal to a direct ``policy.score``),
every kind of bad input (a 4xx that says what was expected), the OpenAI-compatible
chat and models routes through the official ``openai`` client (streamed, and with a
``guided_choice`` list scored as the legal actions are), checkpoint reload,
batching of concurrent requests into fewer forward passes, the bounded queue (503 +
Retry-After), readiness with a missing checkpoint, and the metrics.
"""

from __future__ import annotations

import asyncio
import base64
import json
import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch

from services.common.actions import COLORS
from services.common.images import decode_image, encode_image, payload_to_data_url
from services.common.settings import VLMServerSettings, env_vars, load_settings
from services.vlm_server import prompts
from services.vlm_server.app import create_vlm_app
from services.vlm_server.model import (
    ScoreRequest,
    TinyLlavaSpec,
    VLMPolicy,
    build_processor,
    build_tiny_model,
    build_tokenizer,
    candidates_for,
)
from tests.helpers import serve_app, wait_for_http, wait_not_ready

torch.set_num_threads(1)

COLORS3 = ["red", "blue", "green"]
CONFIGURATION = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


# --------------------------------------------------------------------------- fixtures


def make_checkpoint(path: Path, seed: int) -> Path:
    spec = TinyLlavaSpec()
    tok = build_tokenizer()
    VLMPolicy(build_tiny_model(spec, tok, seed=seed), build_processor(tok, spec), "test").save(path)
    return path


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("vlm")
    return make_checkpoint(root / "tiny-a", 0), make_checkpoint(root / "tiny-b", 1)


@pytest.fixture(scope="module")
def policy(checkpoints) -> VLMPolicy:
    """An independent load of checkpoint A, to compare the server against."""
    return VLMPolicy.load(checkpoints[0])


def settings_for(checkpoint: Path | str, **kw) -> VLMServerSettings:
    kw.setdefault("torch_threads", 1)
    return VLMServerSettings(port=0, checkpoint=str(checkpoint), auth_token=None, **kw)


def wait_ready(url: str) -> None:
    wait_for_http(f"{url}/readyz", timeout=60)


@pytest.fixture(scope="module")
def base_url(checkpoints):
    """The main server: loads checkpoint A from settings at start-up."""
    with serve_app(create_vlm_app(settings_for(checkpoints[0], image_max_side=256))) as url:
        wait_ready(url)
        yield url


@pytest.fixture(scope="module")
def http(base_url):
    with httpx.Client(base_url=base_url, timeout=60.0) as client:
        yield client


def image(seed: int, side: int = 64) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8)


def payload(seed: int, side: int = 64) -> dict:
    return encode_image(image(seed, side)).model_dump()


def propose_body(seed: int = 0, **over) -> dict:
    body = {"goal_image": payload(seed), "image": payload(seed + 1), "history": ["pick up red"], "colors": COLORS3}
    body.update(over)
    return body


def reflect_body(seed: int = 0, **over) -> dict:
    body = propose_body(seed, future_image=payload(seed + 2), plan=["insert red", "pick up blue"])
    body.update(over)
    return body


def post_ok(http: httpx.Client, path: str, body: dict) -> dict:
    resp = http.post(path, json=body)
    assert resp.status_code == 200, f"{path} answered {resp.status_code}: {resp.text[:1000]}"
    return resp.json()


def direct(policy: VLMPolicy, body: dict, reflect: bool = False) -> list[tuple[str, float]]:
    images = [decode_image(body["goal_image"]), decode_image(body["image"])]
    if reflect:
        images.append(decode_image(body["future_image"]))
        text = prompts.reflect_prompt(body["history"], body["plan"], body["colors"])
    else:
        text = prompts.propose_prompt(body["history"], body["colors"])
    return policy.score([ScoreRequest(text, images, candidates_for(body["colors"]))])[0]


def assert_same(served: list[dict], expected: list[tuple[str, float]], tol: float) -> None:
    got = {c["action"]: c["logprob"] for c in served}
    assert set(got) == {a for a, _ in expected}
    for action, logprob in expected:
        assert abs(got[action] - logprob) <= tol, (action, got[action], logprob)


# --------------------------------------------------------------------------- happy paths


def test_ready_and_models(http, policy) -> None:
    assert http.get("/healthz").json() == {"status": "ok"}
    assert http.get("/readyz").json() == {"status": "ready"}
    models = http.get("/v1/models").json()
    assert models == {"object": "list", "data": [{"id": policy.model_version, "object": "model",
                                                  "owned_by": "reflectvlm"}]}


@pytest.mark.parametrize("path", ["/v1/propose", "/v1/reflect"])
def test_policy_routes_return_legal_sorted_actions(http, policy, path) -> None:
    body = reflect_body(3) if path == "/v1/reflect" else propose_body(3)
    out = post_ok(http, path, body)
    legal = candidates_for(COLORS3)
    assert out["action"] in legal
    actions = [c["action"] for c in out["candidates"]]
    assert sorted(actions) == sorted(legal)
    logprobs = [c["logprob"] for c in out["candidates"]]
    assert logprobs == sorted(logprobs, reverse=True) and all(lp < 0 for lp in logprobs)
    assert out["action"] == actions[0]
    assert out["model_version"] == policy.model_version
    assert out["latency_ms"] > 0
    assert_same(out["candidates"], direct(policy, body, reflect=path == "/v1/reflect"), 1e-5)

    top = post_ok(http, path, {**body, "top_k": 3})
    assert [c["action"] for c in top["candidates"]] == actions[:3]
    assert top["action"] == out["action"]


def test_history_is_canonicalised(http, policy) -> None:
    body = propose_body(5, history=["Pick up  RED.", "'insert red'"])
    out = post_ok(http, "/v1/propose", body)
    canonical = {**body, "history": ["pick up red", "insert red"]}
    assert_same(out["candidates"], direct(policy, canonical), 1e-5)


def test_all_palette_colours_and_large_top_k(http) -> None:
    colors = list(COLORS[:8])
    out = post_ok(http, "/v1/propose", propose_body(7, colors=colors, history=[], top_k=64))
    assert len(out["candidates"]) == len(candidates_for(colors)) == 33


# --------------------------------------------------------------------------- bad input


def _bad_base64(body):
    body["image"]["data"] = "!!!not base64!!!"


def _not_png(body):
    body["image"]["data"] = base64.b64encode(b"GIF89a" + b"\0" * 40).decode()


def _wrong_size(body):
    body["image"]["width"] = 65


def _too_big(body):
    body["image"] = payload(1, side=300)


BAD_PROPOSE = [
    ("bad base64", _bad_base64, "base64"),
    ("not a PNG", _not_png, "PNG"),
    ("declared size mismatch", _wrong_size, "does not match"),
    ("image too large", _too_big, "at most 256"),
    ("empty colours", lambda b: b.update(colors=[]), "blue, orange"),
    ("unknown colour", lambda b: b.update(colors=["red", "teal"]), "valid colours are blue"),
    ("duplicate colour", lambda b: b.update(colors=["red", "Red"]), "duplicate"),
    ("too many colours", lambda b: b.update(colors=list(COLORS)), "at most 8"),
    ("colour not a string", lambda b: b.update(colors=[1]), "strings"),
    ("bad history action", lambda b: b.update(history=["jump red"]), "history[0]"),
    ("history colour off the board", lambda b: b.update(history=["pick up pink"]), "history[0]"),
    ("top_k zero", lambda b: b.update(top_k=0), "greater than or equal to 1"),
    ("missing image", lambda b: b.pop("image"), "field required"),
    ("misspelt field", lambda b: b.update(colours=COLORS3), "unknown field"),
]


@pytest.mark.parametrize("name,mutate,needle", BAD_PROPOSE, ids=[b[0] for b in BAD_PROPOSE])
def test_bad_propose_is_a_422_that_says_why(http, name, mutate, needle) -> None:
    body = propose_body(11)
    mutate(body)
    resp = http.post("/v1/propose", json=body)
    assert resp.status_code == 422, resp.text
    assert needle in resp.text, resp.text
    assert resp.json()["error"]


BAD_REFLECT = [
    ("no future image", lambda b: b.pop("future_image"), "future_image"),
    ("empty plan", lambda b: b.update(plan=[]), "plan"),
    ("plan too long", lambda b: b.update(plan=["done"] * 11), "plan"),
    ("bad plan action", lambda b: b.update(plan=["pick up red", "fly"]), "plan[1]"),
    ("bad future image", lambda b: b["future_image"].update(data="AAAA"), "future_image"),
]


@pytest.mark.parametrize("name,mutate,needle", BAD_REFLECT, ids=[b[0] for b in BAD_REFLECT])
def test_bad_reflect_is_a_422_that_says_why(http, name, mutate, needle) -> None:
    body = reflect_body(13)
    mutate(body)
    resp = http.post("/v1/reflect", json=body)
    assert resp.status_code == 422, resp.text
    assert needle in resp.text, resp.text


def test_invalid_action_lists_valid_colours(http) -> None:
    resp = http.post("/v1/propose", json=propose_body(1, history=["insert pink"]))
    assert resp.status_code == 422
    body = resp.json()
    assert "history[0]" in body["error"] and body["detail"]["got"] == "pink"
    assert sorted(body["detail"]["valid"]) == sorted(COLORS3)


def test_service_still_answers_after_bad_input(http) -> None:
    assert http.post("/v1/propose", json={"nonsense": True}).status_code == 422
    assert post_ok(http, "/v1/propose", propose_body(2))["action"] in candidates_for(COLORS3)


# --------------------------------------------------------------------------- perception


SHIPPED = Path(__file__).resolve().parents[2] / "models" / "vlm-default"


def test_perceive_with_a_tower_that_reads_no_concepts_is_a_422_that_says_so(http) -> None:
    resp = http.post("/v1/perceive", json={"image": payload(3), "colors": COLORS3})
    assert resp.status_code == 422 and "reads no concepts" in resp.json()["error"], resp.text
    assert post_ok(http, "/v1/propose", propose_body(3))["action"] in candidates_for(COLORS3)  # and it still serves


@pytest.mark.parametrize("body,needle", [
    ({"image": payload(4)}, "colors"),
    ({"image": payload(4), "colors": ["mauve"]}, "unknown colour"),
    ({"colors": COLORS3}, "image"),
], ids=["no colours", "unknown colour", "no image"])
def test_bad_perceive_is_a_422_that_says_why(http, body, needle) -> None:
    resp = http.post("/v1/perceive", json=body)
    assert resp.status_code == 422 and needle in resp.text, resp.text


def test_perceive_reads_what_the_simulator_knows_with_the_shipped_model() -> None:
    from orchestrator.planners.vlm import SITUATION_FACTS
    from services.common.schemas import PerceiveRequest, TaskSpec
    from services.sim_worker.simulator import Simulator
    from services.vlm_server.service import LocalPolicy

    sim = Simulator(cache_size=1)
    task = TaskSpec(seed=1000005)
    reset = sim.reset(task, 0)
    action = sim.expert(task, reset.state).action  # a pick-up: the piece is then held
    frames = [(reset.state, reset.image)]
    after = sim.step(task, reset.state, action)
    frames.append((after.state, after.image))
    local = LocalPolicy.load(SHIPPED)
    with serve_app(create_vlm_app(settings_for(SHIPPED))) as url:
        wait_ready(url)
        with httpx.Client(base_url=url, timeout=60.0) as client:
            for state, frame in frames:
                body = {"image": frame.model_dump(), "colors": reset.colors}
                served = post_ok(client, "/v1/perceive", body)
                truth = sim.expert(task, state).piece_facts
                assert sorted(served["readings"]) == sorted(reset.colors)
                alone = local.perceive(PerceiveRequest(**body))
                for color in reset.colors:
                    read = served["readings"][color]
                    assert read["present"] > 0.5
                    assert {f: read[f] > 0.5 for f in SITUATION_FACTS} == truth[color].model_dump(), (color, read)
                    for fact, value in read.items():  # the server reads as the model in process does
                        assert abs(value - getattr(alone.readings[color], fact)) < 1e-3
    sim.close()


# --------------------------------------------------------------------------- OpenAI-compatible chat


def test_chat_completions_with_the_openai_client(base_url, policy) -> None:
    openai = pytest.importorskip("openai")
    client = openai.OpenAI(base_url=f"{base_url}/v1", api_key="unused", max_retries=0, timeout=60)
    assert [m.id for m in client.models.list().data] == [policy.model_version]
    url = payload_to_data_url(encode_image(image(21)))
    reply = client.chat.completions.create(
        model="anything",
        max_tokens=5,
        temperature=0,
        messages=[
            {"role": "system", "content": "ignored"},
            {"role": "user", "content": [
                {"type": "text", "text": "The image of the goal state is:"},
                {"type": "image_url", "image_url": {"url": url}},
                {"type": "text", "text": "What action should be taken next?"},
            ]},
        ],
    )
    assert reply.object == "chat.completion" and reply.model == policy.model_version
    assert reply.choices[0].message.role == "assistant" and reply.choices[0].finish_reason == "stop"
    content = reply.choices[0].message.content
    expected = policy.generate(
        f"The image of the goal state is: {prompts.IMAGE_TOKEN} What action should be taken next?",
        [image(21)], 5,
    )
    assert content == expected
    assert reply.usage.prompt_tokens > 0 and reply.usage.total_tokens == (
        reply.usage.prompt_tokens + reply.usage.completion_tokens
    )
    with pytest.raises(openai.UnprocessableEntityError) as info:
        client.chat.completions.create(
            model="x", messages=[{"role": "user", "content": [
                {"type": "image_url", "image_url": {"url": "https://example.com/a.png"}}]}],
        )
    assert "data:image/png" in str(info.value.body)  # the client hands over our {"error": message}


def test_chat_completions_plain_http(http) -> None:
    out = post_ok(http, "/v1/chat/completions", {"model": "m", "messages": [{"role": "user", "content": "hello"}]})
    assert out["object"] == "chat.completion" and out["id"].startswith("chatcmpl-")
    assert isinstance(out["created"], int) and out["choices"][0]["index"] == 0
    assert isinstance(out["choices"][0]["message"]["content"], str)
    assert set(out["usage"]) == {"prompt_tokens", "completion_tokens", "total_tokens"}


@pytest.mark.parametrize(
    "messages,needle",
    [
        ([{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "file:///etc/passwd"}}]}],
         "fetches nothing"),
        ([{"role": "user", "content": [{"type": "image_url", "image_url": {"url": "data:image/png;base64,@@"}}]}],
         "base64"),
        ([{"role": "user", "content": "look at <image>"}], "image_url part"),
        ([{"role": "system", "content": "only a system message"}], "no user text"),
        ([{"role": "user", "content": [{"type": "audio", "audio": {}}]}], "invalid request"),
        ([], "invalid request"),
    ],
)
def test_bad_chat_is_a_422(http, messages, needle) -> None:
    resp = http.post("/v1/chat/completions", json={"model": "m", "messages": messages})
    assert resp.status_code == 422, resp.text
    assert needle in resp.text


def test_non_finite_number_in_a_chat_is_a_422(http) -> None:
    body = '{"model": "m", "temperature": NaN, "messages": [{"role": "user", "content": "hi"}]}'
    resp = http.post("/v1/chat/completions", content=body, headers={"content-type": "application/json"})
    assert resp.status_code == 422, resp.text
    (item,) = resp.json()["detail"]
    assert item["field"] == "body.temperature" and item["got"] == "NaN", item


def test_chat_prompt_over_the_limit_is_a_413_naming_the_limit(checkpoints, policy) -> None:
    settings = settings_for(checkpoints[0], max_prompt_chars=100)
    with serve_app(create_vlm_app(settings, policy=policy)) as url:
        wait_ready(url)
        with httpx.Client(base_url=url, timeout=60) as http:
            short = {"model": "m", "max_tokens": 2, "messages": [{"role": "user", "content": "pick up red " * 8}]}
            assert post_ok(http, "/v1/chat/completions", short)["choices"]
            long = {"model": "m", "messages": [{"role": "system", "content": "x" * 500},  # not part of the prompt
                                               {"role": "user", "content": "hello " * 10},
                                               {"role": "user", "content": [{"type": "text", "text": "red " * 20}]}]}
            resp = http.post("/v1/chat/completions", json=long)
            assert resp.status_code == 413, resp.text
            error = resp.json()["error"]
            assert "141 characters" in error and "at most 100" in error and "REFLECTVLM_VLM_MAX_PROMPT_CHARS" in error


def test_chat_goes_through_the_queue_and_its_limit(checkpoints, policy) -> None:
    slow = CountingPolicy(policy, delay=0.5)
    settings = settings_for(checkpoints[0], max_batch_size=1, max_wait_ms=0, max_queue=1)
    chat = {"model": "m", "max_tokens": 2, "messages": [{"role": "user", "content": "pick up red"}]}
    with serve_app(create_vlm_app(settings, policy=slow)) as url:
        wait_ready(url)
        with httpx.Client(base_url=url, timeout=60) as http:
            before = http.get("/metrics").text
            post_ok(http, "/v1/chat/completions", chat)
            after = http.get("/metrics").text
            count = r"^reflectvlm_vlm_batch_size_count (\S+)$"
            assert float(re.search(count, after, re.M).group(1)) == float(re.search(count, before, re.M).group(1)) + 1
            with ThreadPoolExecutor(6) as pool:
                responses = list(pool.map(
                    lambda i: http.post("/v1/chat/completions", json=chat) if i % 2 else
                    http.post("/v1/propose", json=propose_body(i)), range(6)))
            codes = [r.status_code for r in responses]
            assert 200 in codes and 503 in codes and set(codes) <= {200, 503}, codes
            refused = [r for i, r in enumerate(responses) if i % 2 and r.status_code == 503]
            assert refused, codes  # a chat, too, is refused when the queue is full
            assert int(refused[0].headers["Retry-After"]) >= 1 and "queue is full" in refused[0].json()["error"]
            assert post_ok(http, "/v1/chat/completions", chat)["choices"]


def openai_client(base_url: str):
    openai = pytest.importorskip("openai")
    return openai, openai.OpenAI(base_url=f"{base_url}/v1", api_key="unused", max_retries=0, timeout=60)


def image_chat(seed: int = 21) -> list[dict]:
    """A user message: text, an image, text (its prompt: :func:`image_chat_prompt`)."""
    url = payload_to_data_url(encode_image(image(seed)))
    return [{"role": "user", "content": [
        {"type": "text", "text": "The image of the current state is:"},
        {"type": "image_url", "image_url": {"url": url}},
        {"type": "text", "text": "What action should be taken next?"},
    ]}]


def image_chat_prompt() -> str:
    return f"The image of the current state is: {prompts.IMAGE_TOKEN} What action should be taken next?"


def streamed(client, **kw) -> tuple[str, list]:
    """The joined content of a streamed chat and its chunks."""
    chunks = list(client.chat.completions.create(stream=True, **kw))
    return "".join(c.choices[0].delta.content or "" for c in chunks if c.choices), chunks


def test_streamed_chat_joins_to_the_plain_answer(base_url, policy) -> None:
    _, client = openai_client(base_url)
    kw = {"model": "m", "max_tokens": 5, "messages": image_chat()}
    plain = client.chat.completions.create(**kw)
    content, chunks = streamed(client, stream_options={"include_usage": True}, **kw)
    assert content == plain.choices[0].message.content == policy.generate(image_chat_prompt(), [image(21)], 5)
    assert all(c.object == "chat.completion.chunk" and c.model == policy.model_version for c in chunks)
    assert len({c.id for c in chunks}) == 1 and chunks[0].id.startswith("chatcmpl-")
    first, *pieces, last, usage = chunks
    assert first.choices[0].delta.role == "assistant" and first.choices[0].delta.content == ""
    assert len(pieces) == plain.usage.completion_tokens > 1  # token by token
    assert all(p.choices[0].finish_reason is None and p.choices[0].delta.content for p in pieces)
    assert last.choices[0].finish_reason == "stop" and not last.choices[0].delta.content
    assert usage.choices == [] and usage.usage.model_dump() == plain.usage.model_dump()
    assert all(c.usage is None for c in chunks[:-1])
    _, without_usage = streamed(client, **kw)
    assert without_usage[-1].choices[0].finish_reason == "stop"  # no usage chunk unless asked


def test_streamed_chat_is_server_sent_events_ending_with_done(http) -> None:
    body = {"model": "m", "max_tokens": 3, "stream": True, "messages": [{"role": "user", "content": "pick up red"}]}
    with http.stream("POST", "/v1/chat/completions", json=body) as resp:
        assert resp.status_code == 200 and resp.headers["content-type"].startswith("text/event-stream")
        text = "".join(resp.iter_text())
    events = [e for e in text.split("\n\n") if e]
    assert all(e.startswith("data: ") for e in events) and events[-1] == "data: [DONE]"
    chunks = [json.loads(e.removeprefix("data: ")) for e in events[:-1]]
    assert [c["choices"][0]["finish_reason"] for c in chunks][-1] == "stop"


def test_guided_choice_answers_the_best_scored_choice(base_url, policy) -> None:
    _, client = openai_client(base_url)
    choices = ["pick up red", "insert blue", "reorient green", "a choice of unknown words"]
    expected = policy.score([ScoreRequest(image_chat_prompt(), [image(21)], choices)])[0]
    kw = {"model": "m", "max_tokens": 1, "messages": image_chat()}  # max_tokens never cuts a choice
    reply = client.chat.completions.create(extra_body={"guided_choice": choices}, **kw)
    assert reply.choices[0].message.content == expected[0][0] and reply.choices[0].finish_reason == "stop"
    assert reply.usage.completion_tokens == len(policy.tokenizer(expected[0][0], add_special_tokens=False)["input_ids"])
    content, chunks = streamed(client, extra_body={"guided_choice": choices}, **kw)
    assert content == expected[0][0] and chunks[-1].choices[0].finish_reason == "stop"
    newer = client.chat.completions.create(extra_body={"structured_outputs": {"choice": choices}}, **kw)
    assert newer.choices[0].message.content == expected[0][0]  # vLLM's newer spelling


def test_guided_choice_over_the_legal_actions_is_what_propose_scores(http, policy) -> None:
    """The same prompt through the chat with guided_choice and through /v1/propose
    answers the same action: one scorer."""
    body = propose_body(3)
    text = prompts.propose_prompt(body["history"], body["colors"]).split(prompts.IMAGE_TOKEN)
    urls = [payload_to_data_url(encode_image(decode_image(body[k]))) for k in ("goal_image", "image")]
    parts = [{"type": "text", "text": text[0]}, {"type": "image_url", "image_url": {"url": urls[0]}},
             {"type": "text", "text": text[1]}, {"type": "image_url", "image_url": {"url": urls[1]}},
             {"type": "text", "text": text[2]}]
    legal = candidates_for(body["colors"])
    chat = post_ok(http, "/v1/chat/completions", {"model": "m", "guided_choice": legal,
                                                  "messages": [{"role": "user", "content": parts}]})
    assert chat["choices"][0]["message"]["content"] == post_ok(http, "/v1/propose", body)["action"]


def test_guided_choice_without_images(http, policy) -> None:
    choices = ["done", "pick up red"]
    out = post_ok(http, "/v1/chat/completions", {"model": "m", "guided_choice": choices,
                                                 "messages": [{"role": "user", "content": "what next ?"}]})
    assert out["choices"][0]["message"]["content"] == policy.score([ScoreRequest("what next ?", [], choices)])[0][0][0]


@pytest.mark.parametrize(
    "extra,needle",
    [
        ({"guided_choice": []}, "guided_choice: expected a list of 1 to 64 distinct strings"),
        ({"guided_choice": []}, "got an empty list"),
        ({"guided_choice": "pick up red"}, "got a string (put it in a list)"),
        ({"guided_choice": ["pick up red", 3]}, "guided_choice[1]: expected"),
        ({"guided_choice": ["pick up red", "  "]}, "guided_choice[1]: expected"),
        ({"guided_choice": ["x" * 201]}, "got 201 characters"),
        ({"guided_choice": [f"choice {i}" for i in range(65)]}, "got 65 choices"),
        ({"guided_choice": [f"{i:02d}" + "x" * 198 for i in range(11)]}, "got 2200 characters in all"),
        ({"guided_choice": ["done", "done"]}, "'done' more than once"),
        ({"structured_outputs": {"choice": []}}, "structured_outputs.choice: expected a list"),
        ({"structured_outputs": {"regex": "a+"}}, "only 'choice'"),
        ({"guided_choice": ["done"], "structured_outputs": {"choice": ["insert red"]}}, "differ"),
    ],
)
@pytest.mark.parametrize("stream", [False, True])
def test_bad_guided_choice_is_a_422_that_says_why(base_url, extra, needle, stream) -> None:
    openai, client = openai_client(base_url)
    with pytest.raises(openai.UnprocessableEntityError) as info:  # before any event: a JSON error
        client.chat.completions.create(model="m", messages=[{"role": "user", "content": "hi"}], stream=stream,
                                       extra_body=extra)
    assert needle in str(info.value.body), info.value.body  # the client hands over our {"error": message}


def test_other_guided_decoding_is_refused(http) -> None:
    resp = http.post("/v1/chat/completions", json={"model": "m", "guided_regex": "a+",
                                                   "messages": [{"role": "user", "content": "hi"}]})
    assert resp.status_code == 422 and "guided_regex is not supported" in resp.text, resp.text


def test_a_stream_that_fails_midway_ends_with_an_error_event_and_done() -> None:
    from services.common.schemas import ChatChunkChoice, ChatCompletionChunk, ChatDelta
    from services.vlm_server.app import sse_events

    def chunks():
        yield ChatCompletionChunk(id="c", created=0, model="m",
                                  choices=[ChatChunkChoice(delta=ChatDelta(role="assistant", content=""))])
        raise RuntimeError("the model went away")

    async def collect() -> list[str]:
        return [event async for event in sse_events(chunks())]

    events = asyncio.run(collect())
    assert len(events) == 3 and all(e.startswith("data: ") and e.endswith("\n\n") for e in events)
    assert json.loads(events[0][6:])["choices"][0]["delta"]["role"] == "assistant"
    assert "the model went away" in json.loads(events[1][6:])["error"]["message"]
    assert events[2] == "data: [DONE]\n\n"


@pytest.mark.parametrize("text", ["by by by", "pick up red , done", "unknown words here", "x", "  spaced  out  "])
def test_answer_pieces_join_to_the_answer(policy, text) -> None:
    from services.vlm_server.service import answer_pieces

    pieces = answer_pieces(policy, text)
    assert "".join(pieces) == text and all(pieces)
    assert len(pieces) == len(policy.tokenizer(text, add_special_tokens=False)["input_ids"])
    assert answer_pieces(policy, "") == []


# --------------------------------------------------------------------------- metrics


def test_metrics(http, policy) -> None:
    post_ok(http, "/v1/propose", propose_body(4))
    text = http.get("/metrics").text
    assert re.search(rf'^reflectvlm_vlm_model_info\{{version="{re.escape(policy.model_version)}"\}} 1\.0$',
                     text, re.M), text
    assert re.search(r"^reflectvlm_vlm_batch_size_count [1-9]", text, re.M)
    assert re.search(r"^reflectvlm_vlm_queue_depth 0\.0$", text, re.M)
    assert 'reflectvlm_http_requests_total{method="POST",route="/v1/propose",status="200"}' in text


# --------------------------------------------------------------------------- reload


def reloadable(checkpoint: Path | str, *roots: Path, **kw) -> VLMServerSettings:
    """Settings of a server without a token that may reload checkpoints under ``roots``."""
    return settings_for(checkpoint, reload_roots=[str(r) for r in roots], allow_unauthenticated_reload=True, **kw)


def test_reload_swaps_and_a_bad_path_keeps_the_old(checkpoints, policy, tmp_path) -> None:
    settings = reloadable(checkpoints[0], checkpoints[1].parent, tmp_path)
    with serve_app(create_vlm_app(settings, policy=policy)) as url:
        wait_ready(url)
        with httpx.Client(base_url=url, timeout=60) as http:
            before = post_ok(http, "/v1/propose", propose_body(8))
            assert before["model_version"] == policy.model_version

            resp = http.post("/admin/reload", json={"checkpoint": str(tmp_path / "missing")})
            assert resp.status_code == 422 and "does not exist" in resp.text and "still serving" in resp.text
            (tmp_path / "junk").mkdir()
            (tmp_path / "junk" / "config.json").write_text("{}")
            resp = http.post("/admin/reload", json={"checkpoint": str(tmp_path / "junk")})
            assert resp.status_code == 422, resp.text
            assert post_ok(http, "/v1/propose", propose_body(8))["model_version"] == policy.model_version

            swapped = post_ok(http, "/admin/reload", {"checkpoint": str(checkpoints[1])})
            new_version = swapped["model_version"]
            assert new_version != policy.model_version and swapped["previous_version"] == policy.model_version
            after = post_ok(http, "/v1/propose", propose_body(8))
            assert after["model_version"] == new_version
            assert after["candidates"] != before["candidates"]
            assert http.get("/v1/models").json()["data"][0]["id"] == new_version
            text = http.get("/metrics").text
            assert f'reflectvlm_vlm_model_info{{version="{new_version}"}} 1.0' in text
            assert policy.model_version not in text


def test_reload_without_a_token_is_disabled_unless_allowed(checkpoints, policy) -> None:
    settings = settings_for(checkpoints[0], reload_roots=[str(checkpoints[1].parent)])
    with serve_app(create_vlm_app(settings, policy=policy)) as url:
        wait_ready(url)
        resp = httpx.post(f"{url}/admin/reload", json={"checkpoint": str(checkpoints[1])}, timeout=60)
        assert resp.status_code == 403, resp.text
        error = resp.json()["error"]
        assert "REFLECTVLM_VLM_AUTH_TOKEN" in error and "REFLECTVLM_VLM_ALLOW_UNAUTHENTICATED_RELOAD" in error
        assert httpx.post(f"{url}/admin/reload", json={}, timeout=60).status_code == 403  # before anything else
        assert httpx.get(f"{url}/v1/models").json()["data"][0]["id"] == policy.model_version


def test_reload_with_a_token_needs_it(checkpoints, policy) -> None:
    settings = settings_for(checkpoints[0], reload_roots=[str(checkpoints[1].parent)]).model_copy(
        update={"auth_token": __import__("pydantic").SecretStr("tok")})
    with serve_app(create_vlm_app(settings, policy=policy)) as url:
        wait_for_http(f"{url}/healthz")
        body = {"checkpoint": str(checkpoints[1])}
        assert httpx.post(f"{url}/admin/reload", json=body, timeout=60).status_code == 401
        resp = httpx.post(f"{url}/admin/reload", json=body, headers={"Authorization": "Bearer tok"}, timeout=60)
        assert resp.status_code == 200, resp.text


def test_reload_loads_only_checkpoints_under_the_reload_roots(checkpoints, policy, tmp_path) -> None:
    import shutil

    root, outside = tmp_path / "models", tmp_path / "elsewhere"
    shutil.copytree(checkpoints[1], root / "b")
    shutil.copytree(checkpoints[1], outside / "b")  # loadable, but not under the root
    (root / "link").symlink_to(outside / "b", target_is_directory=True)
    with serve_app(create_vlm_app(reloadable(checkpoints[0], root), policy=policy)) as url:
        wait_ready(url)

        def reload(checkpoint: str) -> httpx.Response:
            return httpx.post(f"{url}/admin/reload", json={"checkpoint": checkpoint}, timeout=60)

        refused = {}
        for checkpoint in (str(outside / "b"), str(outside / "missing"), "/etc", "/no/such/dir", str(root / "link"),
                           "../elsewhere/b", str(root / ".." / "elsewhere" / "b"), "link/../../elsewhere/b"):
            resp = reload(checkpoint)
            assert resp.status_code == 403, (checkpoint, resp.status_code, resp.text)
            refused[checkpoint] = resp.json()["error"].replace(repr(checkpoint), "<path>")
        # the same words whether or not the path exists: nothing is told about the host's files
        assert len(set(refused.values())) == 1, refused
        message = next(iter(refused.values()))
        assert str(root) in message and "REFLECTVLM_VLM_RELOAD_ROOTS" in message
        assert "exist" not in message, message
        assert httpx.get(f"{url}/v1/models").json()["data"][0]["id"] == policy.model_version

        for odd in ("~g", "~root", "~"):  # no home directory expansion: a name under the root, which is not there
            resp = reload(odd)
            assert resp.status_code == 422 and "does not exist" in resp.text, (odd, resp.status_code, resp.text)
        loaded = reload("b")  # relative: under the root
        assert loaded.status_code == 200, loaded.text
        assert loaded.json()["checkpoint"] == str((root / "b").resolve())
        again = reload(str(root / "b"))
        assert again.status_code == 200, again.text


# --------------------------------------------------------------------------- batching and the queue


class CountingPolicy:
    """Wraps a policy: counts ``score`` calls and requests; optionally slow."""

    def __init__(self, inner: VLMPolicy, delay: float = 0.0) -> None:
        self.inner = inner
        self.delay = delay
        self.calls: list[int] = []
        self._lock = threading.Lock()

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def score(self, requests):
        with self._lock:
            self.calls.append(len(requests))
        if self.delay:
            time.sleep(self.delay)
        return self.inner.score(requests)

    def generate(self, *args, **kwargs):
        if self.delay:
            time.sleep(self.delay)
        return self.inner.generate(*args, **kwargs)


def test_concurrent_requests_are_batched_and_match_alone(checkpoints, policy) -> None:
    counting = CountingPolicy(policy)
    settings = settings_for(checkpoints[0], max_batch_size=8, max_wait_ms=300)
    bodies = [propose_body(100 + 3 * i, history=[] if i % 2 else ["pick up blue"]) for i in range(8)]
    alone = [direct(policy, b) for b in bodies]
    with serve_app(create_vlm_app(settings, policy=counting)) as url:
        wait_ready(url)
        counting.calls.clear()  # drop the warm-up
        with httpx.Client(base_url=url, timeout=60) as http:
            barrier = threading.Barrier(len(bodies))

            def call(body):
                barrier.wait()
                return post_ok(http, "/v1/propose", body)

            with ThreadPoolExecutor(len(bodies)) as pool:
                served = list(pool.map(call, bodies))
    print("forward passes for 8 concurrent requests:", counting.calls)
    assert sum(counting.calls) == 8 and len(counting.calls) < 8, counting.calls
    for out, expected in zip(served, alone, strict=True):
        assert_same(out["candidates"], expected, 1e-4)
        assert out["action"] == expected[0][0]


def test_full_queue_is_a_503_with_retry_after(checkpoints, policy) -> None:
    slow = CountingPolicy(policy, delay=0.5)
    settings = settings_for(checkpoints[0], max_batch_size=1, max_wait_ms=0, max_queue=1)
    with serve_app(create_vlm_app(settings, policy=slow)) as url:
        wait_ready(url)
        with httpx.Client(base_url=url, timeout=60) as http:
            with ThreadPoolExecutor(5) as pool:
                responses = list(pool.map(lambda i: http.post("/v1/propose", json=propose_body(i)), range(5)))
            codes = sorted(r.status_code for r in responses)
            assert 200 in codes and 503 in codes and set(codes) <= {200, 503}, codes
            refused = next(r for r in responses if r.status_code == 503)
            assert int(refused.headers["Retry-After"]) >= 1
            assert "queue is full" in refused.json()["error"]
            assert post_ok(http, "/v1/propose", propose_body(1))["action"]
            rejected = re.search(r"^reflectvlm_vlm_queue_rejected_total (\S+)$", http.get("/metrics").text, re.M)
            assert rejected and float(rejected.group(1)) >= 1


# --------------------------------------------------------------------------- readiness


def test_missing_checkpoint_is_not_ready_then_reload_fixes_it(tmp_path, checkpoints) -> None:
    with serve_app(create_vlm_app(reloadable(tmp_path / "no-such-model", checkpoints[0].parent))) as url:
        resp = wait_not_ready(url, "does not exist")
        assert resp.status_code == 503 and "does not exist" in resp.json()["reason"], resp.text
        assert httpx.get(f"{url}/healthz").status_code == 200
        refused = httpx.post(f"{url}/v1/propose", json=propose_body(0), timeout=30)
        assert refused.status_code == 503 and "Retry-After" in refused.headers
        assert httpx.get(f"{url}/v1/models").status_code == 503
        fixed = httpx.post(f"{url}/admin/reload", json={"checkpoint": str(checkpoints[0])}, timeout=60)
        assert fixed.status_code == 200 and fixed.json()["previous_version"] is None
        assert httpx.get(f"{url}/readyz").status_code == 200


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="this machine has a GPU")
def test_cuda_on_a_machine_without_one_is_not_ready_with_the_reason(checkpoints) -> None:
    settings = settings_for(checkpoints[0]).model_copy(update={"device": "cuda"})
    with serve_app(create_vlm_app(settings)) as url:
        resp = wait_not_ready(url, "no CUDA GPU")
        assert resp.status_code == 503 and "no CUDA GPU" in resp.json()["reason"], resp.text


# --------------------------------------------------------------------------- settings and CLI


def test_settings_defaults_env_and_paths(monkeypatch) -> None:
    for key in list(__import__("os").environ):
        if key.upper().startswith("REFLECTVLM_VLM_"):
            monkeypatch.delenv(key)
    s = load_settings(VLMServerSettings)
    assert (s.port, s.checkpoint, s.max_batch_size, s.max_wait_ms, s.max_queue, s.torch_threads,
            s.image_max_side, s.device, s.dtype) == (8002, "models/vlm-default", 16, 0.0, 256, 2, 1024, "cpu",
                                                    "float32")
    assert s.checkpoint_path() == Path(__file__).resolve().parents[2] / "models" / "vlm-default"
    assert s.checkpoint_path("/abs/dir") == Path("/abs/dir")
    monkeypatch.setenv("REFLECTVLM_VLM_MAX_BATCH_SIZE", "4")
    assert load_settings(VLMServerSettings).max_batch_size == 4
    documented = set(re.findall(r"`(REFLECTVLM_[A-Z0-9_]+)`", CONFIGURATION.read_text()))
    assert not set(env_vars(VLMServerSettings)) - documented


def test_cli_knows_the_service() -> None:
    from orchestrator.cli import build_parser

    args = build_parser().parse_args(["serve", "vlm-server", "--port", "9002"])
    assert (args.service, args.port) == ("vlm-server", 9002)
