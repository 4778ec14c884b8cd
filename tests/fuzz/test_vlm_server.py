"""The vlm_server's API under schemathesis: the tiny untrained checkpoint in process.

Besides what schemathesis generates, bodies of ``/v1/propose``, ``/v1/reflect`` and
``/v1/chat/completions`` are also drawn with real PNG images (a random ``data`` is
never a PNG, which would leave the model unexercised) and the board's colours and
actions. ``/admin/reload`` is allowed without a token, its root the fixture's
directory: a generated path is refused (403), fails to load (422) or, when it names
the checkpoint, reloads it.
"""

from __future__ import annotations

import numpy as np
import pytest
import schemathesis
from hypothesis import strategies as st
from schemathesis.python import asgi

from services.common.actions import COLORS, DONE, VERBS
from services.common.images import encode_image, payload_to_data_url
from services.common.settings import VLMServerSettings
from services.vlm_server.app import create_vlm_app
from tests.fixtures import save_tiny_vlm
from tests.fuzz.support import RELOAD_TOO_LONG_BODY, asgi_schema, realistic

pytestmark = pytest.mark.slow  # tens of seconds: thousands of requests

SERVICE = "vlm_server"
MAX_EXAMPLES = 300


def images() -> list[dict]:
    rng = np.random.default_rng(0)
    shapes = [(16, 16), (32, 32), (24, 40), (48, 48)]
    return [encode_image(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for h, w in shapes]


def realistic_bodies():
    payloads = images()
    image = st.sampled_from([p.model_dump() for p in payloads])
    url = st.sampled_from([payload_to_data_url(p) for p in payloads])

    def board(colors: list[str]) -> dict:
        action = st.sampled_from([f"{verb} {color}" for verb in VERBS for color in colors] + [DONE])
        return {"goal_image": image, "image": image, "colors": st.just(colors),
                "history": st.lists(action, max_size=12), "top_k": st.one_of(st.none(), st.integers(1, 8)),
                "future_image": image, "plan": st.lists(action, min_size=1, max_size=3)}

    policy = st.lists(st.sampled_from(COLORS), min_size=1, max_size=4, unique=True).map(board)
    text = st.text(max_size=40)
    part = st.one_of(st.fixed_dictionaries({"type": st.just("text"), "text": text}),
                     st.fixed_dictionaries({"type": st.just("image_url"),
                                            "image_url": st.fixed_dictionaries({"url": url})}))
    message = st.fixed_dictionaries({"role": st.sampled_from(["user", "system", "assistant"]),
                                     "content": st.one_of(text, st.lists(part, min_size=1, max_size=3))})
    chat = {"messages": st.lists(message, min_size=1, max_size=3),
            "max_tokens": st.one_of(st.none(), st.integers(1, 8))}

    def strategy_for(path: str, body: dict):
        if path in ("/v1/propose", "/v1/reflect"):
            keep = ("future_image", "plan") if path == "/v1/reflect" else ()
            fields = policy.flatmap(lambda fields: st.fixed_dictionaries(
                {k: v for k, v in fields.items() if k not in ("future_image", "plan") or k in keep}))
            return fields.map(lambda real: {**body, **real})
        if path == "/v1/chat/completions":
            return st.fixed_dictionaries(chat).map(lambda real: {**body, **real})
        return None

    return strategy_for


@pytest.fixture(scope="module")
def vlm_root(tmp_path_factory):
    return tmp_path_factory.mktemp("vlm-fuzz")


@pytest.fixture(scope="module")
def vlm_schema(fuzz_log, vlm_root):
    checkpoint = save_tiny_vlm(vlm_root / "tiny")
    settings = VLMServerSettings(port=0, checkpoint=str(checkpoint), torch_threads=1, reload_roots=[str(vlm_root)],
                                 allow_unauthenticated_reload=True, max_prompt_chars=2000)
    with asgi_schema(create_vlm_app(settings), SERVICE, fuzz_log, MAX_EXAMPLES) as schema:
        schema.hook(realistic(realistic_bodies()))
        yield schema


schema = schemathesis.pytest.from_fixture("vlm_schema")


@schema.parametrize()
def test_vlm_server_api(case, fuzz_log, vlm_root) -> None:
    fuzz_log.call_and_validate(SERVICE, case)


def test_reload_of_a_too_long_name_is_not_a_server_error(vlm_schema) -> None:
    with asgi.get_client(vlm_schema.app) as client:
        resp = client.post("/admin/reload", json=RELOAD_TOO_LONG_BODY)
    assert resp.status_code < 500, resp.text


def test_a_reload_during_a_reload_is_a_documented_409(vlm_schema) -> None:
    response = vlm_schema.app.openapi()["paths"]["/admin/reload"]["post"]["responses"]["409"]
    assert response["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorResponse"}
