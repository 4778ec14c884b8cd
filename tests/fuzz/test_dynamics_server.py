"""The dynamics_server's API under schemathesis: the tiny untrained pipeline in process.

Besides what schemathesis generates, ``/v1/imagine`` bodies are also drawn with real
square PNG images, well-formed actions and few denoising steps (a random ``data`` is
never a PNG, which would leave the pipeline unexercised). ``/admin/reload`` is
allowed without a token, its root the fixture's directory.
"""

from __future__ import annotations

import numpy as np
import pytest
import schemathesis
from hypothesis import strategies as st
from schemathesis.python import asgi

from services.common.actions import COLORS, DONE, VERBS
from services.common.images import encode_image
from services.common.settings import DynamicsServerSettings
from services.dynamics_server.app import create_dynamics_app
from tests.fixtures import tiny_dynamics
from tests.fuzz.support import RELOAD_TOO_LONG_BODY, asgi_schema, realistic

pytestmark = pytest.mark.slow  # tens of seconds: thousands of requests

SERVICE = "dynamics_server"
MAX_EXAMPLES = 800
MAX_STEPS = 3  # the server's max_inference_steps: more is a 422 before any sampling


def realistic_bodies():
    rng = np.random.default_rng(0)
    image = st.sampled_from([encode_image(rng.integers(0, 256, (side, side, 3), dtype=np.uint8)).model_dump()
                             for side in (16, 32, 48)])
    action = st.sampled_from([f"{verb} {color}" for verb in VERBS for color in COLORS] + [DONE, "Pick Up RED"])
    one = st.fixed_dictionaries({"action": action})
    chain = st.fixed_dictionaries({"actions": st.lists(action, min_size=1, max_size=3)})
    common = st.fixed_dictionaries({"image": image, "num_inference_steps": st.one_of(st.none(), st.integers(1, 2)),
                                    "seed": st.one_of(st.none(), st.integers(0, 2**63 - 1))})

    def strategy_for(path: str, body: dict):
        if path != "/v1/imagine":
            return None
        rest = {k: v for k, v in body.items() if k not in ("action", "actions")}
        return st.tuples(common, st.one_of(one, chain)).map(lambda real: {**rest, **real[0], **real[1]})

    return strategy_for


@pytest.fixture(scope="module")
def dynamics_root(tmp_path_factory):
    return tmp_path_factory.mktemp("dyn-fuzz")


@pytest.fixture(scope="module")
def dynamics_schema(fuzz_log, dynamics_root):
    checkpoint = dynamics_root / "tiny"
    tiny_dynamics(0, steps=2).save(checkpoint)
    settings = DynamicsServerSettings(port=0, checkpoint=str(checkpoint), torch_threads=1,
                                      reload_roots=[str(dynamics_root)], allow_unauthenticated_reload=True,
                                      image_max_side=64, max_actions=3, max_inference_steps=MAX_STEPS)
    with asgi_schema(create_dynamics_app(settings), SERVICE, fuzz_log, MAX_EXAMPLES) as schema:
        schema.hook(realistic(realistic_bodies()))
        yield schema


schema = schemathesis.pytest.from_fixture("dynamics_schema")


@schema.parametrize()
def test_dynamics_server_api(case, fuzz_log, dynamics_root) -> None:
    fuzz_log.call_and_validate(SERVICE, case)


def test_reload_of_a_too_long_name_is_not_a_server_error(dynamics_schema) -> None:
    with asgi.get_client(dynamics_schema.app) as client:
        resp = client.post("/admin/reload", json=RELOAD_TOO_LONG_BODY)
    assert resp.status_code < 500, resp.text
