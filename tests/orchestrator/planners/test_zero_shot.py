"""The zero-shot planner: the answer parser (pure), the request it sends (to a small
recording endpoint under real uvicorn), retries and errors, and a real round trip
through our own vlm_server ``/v1/chat/completions`` with an untrained tiny VLM."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
import torch
from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse
from PIL import Image

from orchestrator.episode import DirectoryFrames, run_episode
from orchestrator.planners import PLANNERS, Observation, create_planner
from orchestrator.planners.zero_shot import (
    ZERO_SHOT_PREFIX,
    ZERO_SHOT_SUFFIX,
    ZeroShotError,
    ZeroShotPlanner,
    chat_content,
    parse_answer,
    zero_shot_prompt,
)
from orchestrator.settings import ZeroShotSettings
from services.common.actions import ActionError, legal_actions
from services.common.images import encode_image
from services.common.schemas import TaskSpec
from services.common.settings import SettingsError, load_settings
from services.vlm_server.prompts import IMAGE_TOKEN, propose_prompt
from tests.helpers import free_port, wait_for_http

torch.set_num_threads(1)

BOARD = ["red", "blue", "green"]


def image(seed: int, side: int = 64):
    return encode_image(np.random.default_rng(seed).integers(0, 256, (side, side, 3), dtype=np.uint8))


def observation(colors=BOARD, history=("pick up red",)) -> Observation:
    return Observation(TaskSpec(seed=3), 0, "state-token", image(1), image(2, side=48), list(history), list(colors),
                       len(history))


def settings(base_url: str, **kw) -> ZeroShotSettings:
    kw.setdefault("backoff_s", 0.01)
    return ZeroShotSettings(base_url=base_url, **kw)


# --------------------------------------------------------------------------- the answer parser


@pytest.mark.parametrize(
    "answer,expected",
    [
        ("Pick up red.", "pick up red"),
        ("insert blue\n", "insert blue"),
        ("  PUT DOWN Green  ", "put down green"),
        ('"reorient red"', "reorient red"),
        ("**insert blue**", "insert blue"),
        ("Done.", "done"),
        ("I would pick up the red piece", "pick up red"),  # supported: first <verb> [article] <colour>
        ("Action: insert blue", "insert blue"),
        ("pick-up red!", "pick up red"),
        ("pick up red, then insert red", "pick up red"),
        ("reorient the blue brick.\nThen insert it.", "reorient blue"),  # only the first line counts
        ("\n\ninsert green\nignored", "insert green"),
    ],
)
def test_parse_answer_finds_the_action(answer, expected) -> None:
    assert parse_answer(answer, BOARD) == expected


@pytest.mark.parametrize(
    "answer,needle",
    [
        ("banana", "unknown action"),
        ("pick up yellow", "yellow"),  # a palette colour not on this board
        ("I would insert the purple one", "purple"),
        ("", "no words"),
        ("...", "no words"),
        ("pick up", "names no colour"),
        ("the task is not done", "unknown action"),  # 'done' counts only as the whole answer
        ("first think.\npick up red", "unknown action"),  # the action must be on the first line
    ],
)
def test_parse_answer_rejects_what_is_not_a_legal_action(answer, needle) -> None:
    with pytest.raises(ActionError, match=needle):
        parse_answer(answer, BOARD)


def test_every_legal_action_parses_as_itself() -> None:
    for action in legal_actions(BOARD):
        assert parse_answer(action.title() + ".", BOARD) == action


# --------------------------------------------------------------------------- prompt and settings


def test_prompt_and_content_parts() -> None:
    prompt = zero_shot_prompt(["pick up red"], BOARD)
    assert prompt == f"{ZERO_SHOT_PREFIX}\n\n{propose_prompt(['pick up red'], BOARD)}\n\n{ZERO_SHOT_SUFFIX}"
    assert prompt.count(IMAGE_TOKEN) == 2
    parts = chat_content(prompt, [image(1), image(2)])
    assert [p["type"] for p in parts] == ["text", "image_url", "text", "image_url", "text"]
    assert "".join(p.get("text", IMAGE_TOKEN) for p in parts) == prompt
    assert parts[1]["image_url"]["url"].startswith("data:image/png;base64,")
    with pytest.raises(ValueError, match="2 <image> tokens but 1 images"):
        chat_content(prompt, [image(1)])


def test_settings_from_the_environment(monkeypatch) -> None:
    defaults = load_settings(ZeroShotSettings)
    assert (defaults.base_url, defaults.model, defaults.api_key, defaults.timeout_s, defaults.image_side,
            defaults.max_tokens) == ("http://127.0.0.1:8002/v1", "reflectvlm", None, 120.0, 336, 16)
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_BASE_URL", "https://api.example.com/v1/")
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_MODEL", "gpt-4o")
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_API_KEY", "sk-test")
    got = load_settings(ZeroShotSettings)
    assert got.chat_url == "https://api.example.com/v1/chat/completions" and got.model == "gpt-4o"
    assert got.api_key.get_secret_value() == "sk-test" and "sk-test" not in repr(got)
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_IMAGE_SIDE", "0")
    with pytest.raises(SettingsError, match="REFLECTVLM_ZERO_SHOT_IMAGE_SIDE"):
        load_settings(ZeroShotSettings)
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_IMAGE_SIDE", "336")
    assert defaults.choice_field == "none"
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_CHOICE_FIELD", "structured_outputs")
    assert load_settings(ZeroShotSettings).choice_field == "structured_outputs"
    monkeypatch.setenv("REFLECTVLM_ZERO_SHOT_CHOICE_FIELD", "guided")
    with pytest.raises(SettingsError, match="REFLECTVLM_ZERO_SHOT_CHOICE_FIELD.*guided_choice"):
        load_settings(ZeroShotSettings)


# --------------------------------------------------------------------------- against a recording endpoint


def recording_app(answers: list, statuses: list[int] | None = None) -> tuple[FastAPI, list[dict]]:
    """An OpenAI-style endpoint that records requests, answers ``answers`` in turn
    (the last one repeats) after first answering each status in ``statuses``."""
    app = FastAPI()
    seen: list[dict] = []
    pending = list(statuses or [])

    @app.post("/v1/chat/completions")
    async def chat(request: Request):
        body = await request.json()
        seen.append({"body": body, "auth": request.headers.get("authorization")})
        if pending:
            status = pending.pop(0)
            return JSONResponse({"error": {"message": f"status {status}"}}, status_code=status,
                                headers={"Retry-After": "0"})
        content = answers[min(len(seen) - 1, len(answers) - 1)]
        return {"id": "x", "object": "chat.completion", "created": 0, "model": "fake-vlm-1",
                "choices": [{"index": 0, "message": {"role": "assistant", "content": content},
                             "finish_reason": "stop"}]}

    return app, seen


def decoded_size(url: str) -> tuple[int, int]:
    png = base64.b64decode(url.split(",", 1)[1])
    return Image.open(io.BytesIO(png)).size


def test_request_shape_and_a_legal_answer(live_server) -> None:
    app, seen = recording_app(["Pick up red."])
    planner = create_planner("zero-shot", zero_shot=settings(f"{live_server(app)}/v1", api_key="sk-x"),
                             sim=object(), policy=object())
    assert isinstance(planner, ZeroShotPlanner) and PLANNERS["zero-shot"] is ZeroShotPlanner
    decision = planner.act(observation())
    assert decision.action == "pick up red" and decision.invalid is None
    assert decision.model_versions == {"zero_shot": "fake-vlm-1"}
    assert set(decision.timings) == {"vlm"} and decision.timings["vlm"] > 0
    (request,) = seen
    body = request["body"]
    assert request["auth"] == "Bearer sk-x"
    assert body["model"] == "reflectvlm" and body["temperature"] == 0 and body["max_tokens"] == 16
    assert "guided_choice" not in body and "structured_outputs" not in body  # free text by default
    (message,) = body["messages"]
    parts = message["content"]
    assert message["role"] == "user"
    assert [p["type"] for p in parts] == ["text", "image_url", "text", "image_url", "text"]
    assert parts[0]["text"].startswith(ZERO_SHOT_PREFIX) and parts[-1]["text"].endswith(ZERO_SHOT_SUFFIX)
    assert "pick up red" in parts[2]["text"] + parts[4]["text"]  # the history
    assert [decoded_size(p["image_url"]["url"]) for p in parts[1::2]] == [(336, 336), (336, 336)]
    planner.close()


@pytest.mark.parametrize("field", ["guided_choice", "structured_outputs"])
def test_the_legal_actions_go_as_a_choice_list_when_asked(live_server, field) -> None:
    app, seen = recording_app(["insert blue"])
    planner = ZeroShotPlanner(settings(f"{live_server(app)}/v1", choice_field=field))
    assert planner.act(observation()).action == "insert blue"
    body = seen[0]["body"]
    sent = body["guided_choice"] if field == "guided_choice" else body["structured_outputs"]["choice"]
    assert sent == legal_actions(BOARD) and ("structured_outputs" in body) == (field == "structured_outputs")
    planner.close()


def test_an_unparsable_answer_is_an_invalid_step(live_server) -> None:
    long = "banana " * 60
    app, _ = recording_app(["banana", "pick up yellow", long, None])
    planner = ZeroShotPlanner(settings(f"{live_server(app)}/v1"))
    reasons = []
    for answer in ("banana", "pick up yellow", long.strip(), ""):  # the last: content null
        decision = planner.act(observation())
        assert decision.action == answer[:200] and len(decision.action) <= 200
        assert decision.invalid is not None and decision.invalid.startswith("unparsable answer: ")
        assert len(decision.invalid) <= 300
        assert decision.model_versions == {"zero_shot": "fake-vlm-1"}
        reasons.append(decision.invalid)
    assert "'yellow'" in reasons[1] and "red, blue, green" in reasons[1]  # says what the board has


def test_503_and_429_are_retried(live_server) -> None:
    app, seen = recording_app(["insert blue"], statuses=[503, 429])
    planner = ZeroShotPlanner(settings(f"{live_server(app)}/v1", retries=2))
    assert planner.act(observation()).action == "insert blue"
    assert len(seen) == 3


def test_a_4xx_names_the_endpoint_and_status(live_server) -> None:
    app, seen = recording_app(["insert blue"], statuses=[401])
    url = f"{live_server(app)}/v1"
    planner = ZeroShotPlanner(settings(url, retries=3))
    with pytest.raises(ZeroShotError, match=r"answered 401") as info:
        planner.act(observation())
    assert f"{url}/chat/completions" in str(info.value) and info.value.status == 401
    assert len(seen) == 1  # not retried


def test_an_unreachable_endpoint_gives_up_after_retries() -> None:
    planner = ZeroShotPlanner(settings(f"http://127.0.0.1:{free_port()}/v1", retries=1, backoff_s=0.0))
    with pytest.raises(ZeroShotError, match="gave up after 2 attempts"):
        planner.act(observation())


def test_episode_loop_spends_invalid_steps(tmp_path, live_server) -> None:
    from services.sim_worker.simulator import Simulator

    sim = Simulator()
    try:
        colors = sim.reset(TaskSpec(seed=3), 0, (64, 64)).colors
        app, seen = recording_app(["I am not sure.", f"pick up {colors[0]}"])
        planner = ZeroShotPlanner(settings(f"{live_server(app)}/v1"))
        record = run_episode(sim, planner, TaskSpec(seed=3), 0, max_steps=2, image_size=(64, 64),
                             frames=DirectoryFrames(tmp_path))
    finally:
        sim.close()
    first, second = record.steps
    assert not first.executed and first.reason.startswith("unparsable answer") and first.action == "I am not sure."
    assert second.action == f"pick up {colors[0]}" and second.executed
    assert record.model_versions["zero_shot"] == "fake-vlm-1" and len(seen) == 2
    history = [p["text"] for p in seen[1]["body"]["messages"][0]["content"] if p["type"] == "text"]
    assert "executed actions are: none" in " ".join(history)  # the invalid step is not history


# --------------------------------------------------------------------------- our own vlm_server


def test_round_trip_through_our_vlm_server(live_server) -> None:
    from services.common.settings import VLMServerSettings
    from services.vlm_server.app import create_vlm_app
    from services.vlm_server.model import TinyLlavaSpec, VLMPolicy, build_processor, build_tiny_model, build_tokenizer

    spec, tok = TinyLlavaSpec(), build_tokenizer()
    policy = VLMPolicy(build_tiny_model(spec, tok, seed=0), build_processor(tok, spec), "tiny-untrained")
    server = VLMServerSettings(port=0, checkpoint="unused", auth_token=None, torch_threads=1, image_max_side=512)
    base = live_server(create_vlm_app(server, policy=policy))
    wait_for_http(f"{base}/readyz", timeout=60)
    planner = ZeroShotPlanner(settings(f"{base}/v1", max_tokens=4))
    decision = planner.act(observation())
    assert decision.model_versions == {"zero_shot": "tiny-untrained"}
    if decision.invalid is None:
        assert decision.action in legal_actions(BOARD)
    else:
        assert decision.invalid.startswith("unparsable answer: ") and len(decision.action) <= 200


def test_with_a_choice_list_our_vlm_server_answers_a_legal_action(live_server) -> None:
    """Through our own server, each way of sending the legal actions gets a legal
    action back, the one the model scores best (the same for both fields)."""
    from services.common.settings import VLMServerSettings
    from services.vlm_server.app import create_vlm_app
    from services.vlm_server.model import TinyLlavaSpec, VLMPolicy, build_processor, build_tiny_model, build_tokenizer

    spec, tok = TinyLlavaSpec(), build_tokenizer()
    policy = VLMPolicy(build_tiny_model(spec, tok, seed=0), build_processor(tok, spec), "tiny-untrained")
    server = VLMServerSettings(port=0, checkpoint="unused", auth_token=None, torch_threads=1, image_max_side=512)
    base = live_server(create_vlm_app(server, policy=policy))
    wait_for_http(f"{base}/readyz", timeout=60)
    actions = []
    for field in ("guided_choice", "structured_outputs"):
        planner = ZeroShotPlanner(settings(f"{base}/v1", max_tokens=1, choice_field=field))
        decision = planner.act(observation())
        planner.close()
        assert decision.invalid is None and decision.action in legal_actions(BOARD), decision
        actions.append(decision.action)
    assert actions[0] == actions[1]
