"""The sim_worker's API under schemathesis: the real MuJoCo simulator in process.

Besides what schemathesis generates from the document, bodies of ``/v1/step``,
``/v1/rollout`` and ``/v1/expert`` are also drawn with a real board, state token and
well-formed actions (a random token is always a 422, which would leave the physics
unexercised). A second, small run fuzzes a worker behind a bearer token with a 1 kB
body limit, without the token: every answer is the documented 401 or 413.
"""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import strategies as st

from services.common.actions import DONE, VERBS
from services.common.schemas import TaskSpec
from services.common.settings import SimWorkerSettings
from services.sim_worker.app import create_sim_app
from tests.fuzz.support import asgi_schema, realistic

pytestmark = pytest.mark.slow  # tens of seconds: thousands of requests

SERVICE = "sim_worker"
MAX_EXAMPLES = 200
TASK = TaskSpec(seed=3)  # a small board the expert solves in a few steps
EXPERT_STEPS = 4


def real_states(sim) -> tuple[list[str], list[str]]:
    """State tokens along the expert's solution of :data:`TASK`, and the board's actions."""
    reset = sim.reset(TASK, 0, (16, 16))
    states, state = [reset.state], reset.state
    for _ in range(EXPERT_STEPS):
        state = sim.step(TASK, state, sim.expert(TASK, state).action, (16, 16)).state
        states.append(state)
    actions = [f"{verb} {color}" for verb in VERBS for color in reset.colors] + [DONE, "pick up yellow", "Insert RED"]
    return states, actions


def realistic_bodies(states: list[str], actions: list[str]):
    task = TASK.model_dump()
    state = st.sampled_from(states)
    action = st.sampled_from(actions)

    size = st.sampled_from([16, [24, 16], 32])  # within the worker's max_image_size (the document allows 1024)

    def strategy_for(path: str, body: dict):
        fields = {"task": st.just(task), "state": state}
        if path == "/v1/step":
            fields.update(action=action, image_size=size)
        elif path == "/v1/rollout":
            fields.update(actions=st.lists(action, min_size=1, max_size=4), image_size=size)
        elif path != "/v1/expert":
            return None
        return st.fixed_dictionaries(fields).map(lambda real: {**body, **real})

    return strategy_for


@pytest.fixture(scope="module")
def sim_schema(fuzz_log):
    settings = SimWorkerSettings(port=0, default_image_size=16, max_image_size=32, model_cache_size=4)
    app = create_sim_app(settings)
    with asgi_schema(app, SERVICE, fuzz_log, MAX_EXAMPLES) as schema:
        schema.hook(realistic(realistic_bodies(*real_states(app.state.simulator))))
        yield schema


schema = schemathesis.pytest.from_fixture("sim_schema")


@schema.parametrize()
def test_sim_worker_api(case, fuzz_log) -> None:
    fuzz_log.call_and_validate(SERVICE, case)


GUARDED = "sim_worker (token, 1 kB bodies)"
TOKEN = "fuzz-token"


@pytest.fixture(scope="module")
def guarded_sim_schema(fuzz_log):
    settings = SimWorkerSettings(port=0, default_image_size=16, max_image_size=32, model_cache_size=1,
                                 auth_token=TOKEN, max_body_bytes=1024)
    with asgi_schema(create_sim_app(settings), GUARDED, fuzz_log, 10, token=TOKEN) as schema:
        yield schema


guarded = schemathesis.pytest.from_fixture("guarded_sim_schema")


@guarded.parametrize()
def test_guarded_sim_worker_api(case, fuzz_log) -> None:
    fuzz_log.call_and_validate(GUARDED, case)
