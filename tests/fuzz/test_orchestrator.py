"""The orchestrator's API under schemathesis: the real Redis (a key prefix of its own,
deleted afterwards), the MuJoCo simulator in process and a scripted policy (the
policy's answers are not under test here, the API is).

Besides what schemathesis generates (a random mode is always a 422), episode and
evaluation bodies are also drawn with registered modes and small bounds, so episodes
and evaluations run (and fill the bounded queue: 503 + Retry-After); path ids are also
drawn from records that exist.

The replica's queue is small (2 waiting episodes), so a burst of episodes is answered
503 + Retry-After as documented: here a 503 is not a server error (it must still
match the document).

Excluded: ``POST /v1/dagger/runs``: a valid body starts a ``reflectvlm dagger`` training
process in a session of its own, which outlives the test (the run's other routes are
fuzzed: with no run there, they answer 404 or 422).
"""

from __future__ import annotations

import os
import time
import uuid

import pytest
import schemathesis
from hypothesis import strategies as st
from schemathesis.python import asgi

from orchestrator.api import create_orchestrator_app
from orchestrator.settings import OrchestratorSettings
from orchestrator.store import EpisodeStore
from orchestrator.up import redis_answers
from services.common.actions import legal_actions
from services.sim_worker.simulator import Simulator
from tests.fuzz.support import asgi_schema, realistic
from tests.orchestrator.scripted import ScriptedPolicy

SERVICE = "orchestrator"
MAX_EXAMPLES = 200
REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
MODES = ["expert", "random", "propose", "reflect-sim"]  # cheap with the in-process sim and a scripted policy
TASK = {"seed": 3}  # a small board the expert solves in a few steps

pytestmark = [pytest.mark.slow,  # tens of seconds: thousands of requests
              pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")]


def wait_done(client, kind: str, ident: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        doc = client.get(f"/v1/{kind}/{ident}").json()
        if doc.get("status") != "running" or time.monotonic() > deadline:
            return doc
        time.sleep(0.05)


def seed_records(app) -> dict[str, list[str]]:
    """An episode and an evaluation that completed, for the path ids."""
    with asgi.get_client(app) as client:
        episode = client.post("/v1/episodes", json={"task": TASK, "mode": "expert", "max_steps": 8}).json()
        evaluation = client.post("/v1/evaluations", json={"modes": ["expert"], "tasks": "eval100", "limit": 1,
                                                          "max_steps": 4}).json()
        for kind, ident in (("episodes", episode["episode_id"]), ("evaluations", evaluation["evaluation_id"])):
            assert wait_done(client, kind, ident)["status"] != "running"
    return {"episode_id": [episode["episode_id"]], "evaluation_id": [evaluation["evaluation_id"]]}


def realistic_bodies():
    small = {"horizon": st.integers(1, 3), "reflect_rounds": st.integers(1, 2)}
    episode = st.fixed_dictionaries({
        "task": st.sampled_from([TASK, {"seed": 5}, {"seed": 3, "failure_rate": 0.5}]),
        "mode": st.sampled_from(MODES), "max_steps": st.integers(1, 6), "init_seed": st.integers(0, 3),
        "seed": st.integers(0, 3), **small})
    evaluation = st.fixed_dictionaries({
        "modes": st.lists(st.sampled_from(MODES[:2]), min_size=1, max_size=2, unique=True),
        "tasks": st.sampled_from(["eval100", "train", "seeds:0-3", "eval2"]), "limit": st.integers(0, 2),
        "seeds": st.integers(1, 2), "max_steps": st.integers(1, 4), "concurrency": st.integers(1, 2),
        "filmstrips": st.integers(0, 1), **small})

    def strategy_for(path: str, body: dict):
        if path == "/v1/episodes":
            return episode.map(lambda real: {**body, **real})
        if path == "/v1/evaluations":
            return evaluation.map(lambda real: {**body, **real})
        return None

    return strategy_for


def existing_ids(ids: dict[str, list[str]]):
    def strategy_for(path: str, params: dict):
        known = {name: st.sampled_from(ids[name]) for name in params if name in ids}
        return st.fixed_dictionaries(known).map(lambda real: {**params, **real}) if known else None

    return strategy_for


@pytest.fixture(scope="module")
def orchestrator_schema(fuzz_log, tmp_path_factory):
    prefix = f"reflectvlm-fuzz-{uuid.uuid4().hex[:8]}"
    settings = OrchestratorSettings(
        port=0, redis_url=REDIS_URL, redis_prefix=prefix, runs_dir=str(tmp_path_factory.mktemp("orch") / "runs"),
        episode_workers=1, max_pending_episodes=2, evaluation_workers=1, max_steps_limit=8,
        max_evaluation_episodes=4, service_retries=0)
    sim = Simulator(cache_size=4, default_image_size=(32, 32))
    policy = ScriptedPolicy(lambda request: legal_actions(request.colors)[0])
    app = create_orchestrator_app(settings, sim=sim, policy=policy)
    try:
        with asgi_schema(app, SERVICE, fuzz_log, MAX_EXAMPLES, busy_503=True) as schema:
            schema.hook(realistic(realistic_bodies()))
            schema.hook(realistic(existing_ids(seed_records(app)), part="path_parameters"))
            yield schema
    finally:
        sim.close()
        EpisodeStore(REDIS_URL, prefix=prefix).clear()


schema = schemathesis.pytest.from_fixture("orchestrator_schema").exclude(method="POST", path="/v1/dagger/runs")


@schema.parametrize()
def test_orchestrator_api(case, fuzz_log) -> None:
    fuzz_log.call_and_validate(SERVICE, case)


def test_every_route_that_answers_409_documents_it(orchestrator_schema) -> None:
    paths = orchestrator_schema.app.openapi()["paths"]
    for path in ("/v1/dagger/runs", "/v1/dagger/runs/{run_id}/evaluations", "/v1/evaluations/{evaluation_id}/resume"):
        response = paths[path]["post"]["responses"]["409"]
        assert response["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/ErrorResponse"}
