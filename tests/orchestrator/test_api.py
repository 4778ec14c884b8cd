"""The orchestrator API (DESIGN.md 3.4) under real uvicorn on loopback, with the real
Redis (a key prefix of its own, deleted afterwards) and the simulator in process."""

from __future__ import annotations

import json
import os
import time
import uuid

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402

from orchestrator.api import create_orchestrator_app  # noqa: E402
from orchestrator.settings import OrchestratorSettings  # noqa: E402
from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import redis_answers  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402
from tests.helpers import free_port  # noqa: E402
from tests.orchestrator.scripted import ScriptedPolicy, SlowSim  # noqa: E402

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
TASK = {"seed": 3}  # a small board the expert solves in a few steps
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


pytestmark = pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")


@pytest.fixture(scope="module")
def sim():
    simulator = Simulator()
    yield simulator
    simulator.close()


@pytest.fixture
def prefix():
    name = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    yield name
    EpisodeStore(REDIS_URL, prefix=name).clear()


def settings(prefix: str, tmp_path, **overrides) -> OrchestratorSettings:
    values = dict(port=0, redis_url=REDIS_URL, redis_prefix=prefix, runs_dir=str(tmp_path / "runs"),
                  episode_workers=2, service_retries=0)
    values.update(overrides)
    return OrchestratorSettings(**values)


@pytest.fixture
def api(live_server, sim, prefix, tmp_path):
    return live_server(create_orchestrator_app(settings(prefix, tmp_path), sim=sim))


def wait_done(base: str, kind: str, ident: str, timeout: float = 60.0) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        resp = httpx.get(f"{base}/v1/{kind}/{ident}", timeout=5)
        assert resp.status_code == 200, resp.text
        doc = resp.json()
        if doc["status"] != "running":
            return doc
        assert time.monotonic() < deadline, f"{kind} {ident} still running after {timeout}s: {doc}"
        time.sleep(0.05)


def start_episode(base: str, **body) -> str:
    resp = httpx.post(f"{base}/v1/episodes", json={"task": TASK, "init_seed": 0, **body}, timeout=10)
    assert resp.status_code == 202, resp.text
    return resp.json()["episode_id"]


def test_expert_episode_record_and_filmstrip(api, prefix, tmp_path) -> None:
    assert httpx.get(f"{api}/readyz").status_code == 200
    episode_id = start_episode(api, mode="expert")
    record = wait_done(api, "episodes", episode_id)
    assert record["status"] == "completed" and record["success"] is True, record
    assert record["episode_id"] == episode_id and record["mode"] == "expert"
    assert record["task"]["seed"] == TASK["seed"] and record["init_seed"] == 0
    assert record["num_steps"] == len(record["steps"]) >= 2
    step = record["steps"][0]
    assert {"action", "executed", "proposed", "plan", "timings"} <= set(step)
    assert step["executed"] is True and "sim" in step["timings"] and "policy" in step["timings"]
    assert record["started_at"] >= record["created_at"] and record["finished_at"] >= record["started_at"]

    strip = httpx.get(f"{api}/v1/episodes/{episode_id}/filmstrip.png", timeout=30)
    assert strip.status_code == 200 and strip.headers["content-type"] == "image/png"
    assert strip.content.startswith(PNG_MAGIC)

    # any replica answers for any episode: a second app over the same Redis, no simulator of its own
    other = create_orchestrator_app(settings(prefix, tmp_path))
    from tests.helpers import serve_app

    with serve_app(other) as other_base:
        again = httpx.get(f"{other_base}/v1/episodes/{episode_id}").json()
    assert again["steps"] == record["steps"]


def test_episode_video_is_an_h264_mp4_of_its_frames_in_redis(api, prefix, tmp_path) -> None:
    import imageio.v2 as imageio

    episode_id = start_episode(api, mode="expert")
    record = wait_done(api, "episodes", episode_id)
    resp = httpx.get(f"{api}/v1/episodes/{episode_id}/video.mp4", params={"fps": 2}, timeout=60)
    assert resp.status_code == 200 and resp.headers["content-type"] == "video/mp4", resp.text
    path = tmp_path / "episode.mp4"
    path.write_bytes(resp.content)
    reader = imageio.get_reader(path, format="FFMPEG")
    frames, meta = [f for f in reader], reader.get_meta_data()
    reader.close()
    assert len(frames) == record["num_steps"] + 1 and meta["codec"] == "h264" and meta["fps"] == 2.0
    assert frames[0].shape[0] % 16 == 0 and frames[0].shape[1] % 16 == 0

    EpisodeStore(REDIS_URL, prefix=prefix).save_episode("noframes", {**record, "episode_id": "noframes"})
    resp = httpx.get(f"{api}/v1/episodes/noframes/video.mp4")
    assert resp.status_code == 404 and "no frames" in resp.json()["error"], resp.text
    resp = httpx.get(f"{api}/v1/episodes/{episode_id}/video.mp4", params={"fps": 0})
    assert resp.status_code == 422 and resp.json()["detail"][0]["field"] == "query.fps", resp.text


def test_random_episode_stops_at_max_steps(api) -> None:
    episode_id = start_episode(api, mode="random", max_steps=3, seed=3)  # seed 3 says "done" only at step 12
    record = wait_done(api, "episodes", episode_id)
    assert record["status"] == "completed" and record["num_steps"] == 3
    assert record["request"]["max_steps"] == 3 and record["request"]["seed"] == 3
    assert all(isinstance(s["action"], str) for s in record["steps"])


def test_progress_is_stored_while_running(api) -> None:
    episode_id = start_episode(api, mode="random", max_steps=10, seed=3)
    seen_running_with_steps = False
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        doc = httpx.get(f"{api}/v1/episodes/{episode_id}").json()
        if doc["status"] == "running" and doc["steps"]:
            seen_running_with_steps = True
        if doc["status"] != "running":
            break
        time.sleep(0.02)
    assert seen_running_with_steps and doc["status"] == "completed" and doc["num_steps"] == 10


def test_unknown_ids_are_404(api) -> None:
    for path in ("episodes/nope", "episodes/nope/filmstrip.png", "episodes/nope/video.mp4", "evaluations/nope"):
        resp = httpx.get(f"{api}/v1/{path}")
        assert resp.status_code == 404 and "nope" in resp.json()["error"], (path, resp.text)


def test_bad_requests_are_422_saying_what_is_valid(api) -> None:
    resp = httpx.post(f"{api}/v1/episodes", json={"task": TASK, "init_seed": 0, "mode": "telepathy"})
    assert resp.status_code == 422
    body = resp.json()
    assert "telepathy" in body["error"] and "expert" in body["error"]
    assert "random" in body["detail"]["valid"] and body["detail"]["got"] == "telepathy"

    resp = httpx.post(f"{api}/v1/episodes", json={"task": {"seed": -1}, "mode": "expert"})
    assert resp.status_code == 422 and resp.json()["detail"][0]["field"] == "body.task.seed"

    resp = httpx.post(f"{api}/v1/episodes", json={"task": TASK, "mode": "expert", "max_steps": 10_000})
    assert resp.status_code == 422 and "max_steps" in resp.json()["error"]

    resp = httpx.post(f"{api}/v1/evaluations", json={"modes": ["expert"], "tasks": "everything"})
    assert resp.status_code == 422 and "eval100" in resp.json()["error"]
    resp = httpx.post(f"{api}/v1/evaluations", json={"modes": ["expert", "telepathy"], "tasks": "eval1"})
    assert resp.status_code == 422 and "telepathy" in resp.json()["error"]


def test_reflect_rounds_reach_the_planner_and_are_bounded(live_server, sim, prefix, tmp_path) -> None:
    # the reflection swaps the first two colours' pick-ups: every round revises, so R rounds are made per step
    def swap(req):
        first, second = (f"pick up {c}" for c in req.colors[:2])
        return {first: second, second: first}.get(req.plan[0], req.plan[0])

    policy = ScriptedPolicy(lambda req: f"pick up {req.colors[0]}", revise=swap)
    base = live_server(create_orchestrator_app(settings(prefix, tmp_path), sim=sim, policy=policy))
    episode_id = start_episode(base, mode="reflect-sim", horizon=1, reflect_rounds=2, max_steps=1)
    record = wait_done(base, "episodes", episode_id)
    assert record["status"] == "completed", record
    (step,) = record["steps"]
    assert step["reflections"] == 2 and step["proposed"] is None  # round 2 swapped back to the proposal
    for rounds in (0, 6):
        resp = httpx.post(f"{base}/v1/episodes", json={"task": TASK, "mode": "reflect-sim", "reflect_rounds": rounds})
        assert resp.status_code == 422, resp.text
        assert resp.json()["detail"][0]["field"] == "body.reflect_rounds" and resp.json()["detail"][0]["got"] == rounds


def test_a_failing_service_fails_the_episode_with_its_reason(live_server, prefix, tmp_path) -> None:
    dead_sim = f"http://127.0.0.1:{free_port()}"
    base = live_server(create_orchestrator_app(settings(prefix, tmp_path, sim_urls=[dead_sim])))
    record = wait_done(base, "episodes", start_episode(base, mode="expert"))
    assert record["status"] == "failed" and "gave up" in record["reason"] and dead_sim in record["reason"]
    assert record["finished_at"] is not None


def test_evaluation_runs_in_the_background_and_stores_its_summary(api, tmp_path) -> None:
    resp = httpx.post(f"{api}/v1/evaluations", json={"modes": ["expert", "random"], "tasks": "seeds:3-3",
                                                     "seeds": 1, "max_steps": 3, "concurrency": 2})
    assert resp.status_code == 202, resp.text
    created = resp.json()
    doc = wait_done(api, "evaluations", created["evaluation_id"])
    assert doc["status"] == "completed", doc
    assert doc["episodes_total"] == 2 and set(doc["summary"]["modes"]) == {"expert", "random"}
    assert doc["summary"]["modes"]["random"]["completed"] == 1
    assert (tmp_path / "runs" / "evaluations" / created["evaluation_id"] / "summary.json").exists()


def test_redis_down_is_a_503_with_a_message_not_a_hang(live_server, tmp_path) -> None:
    closed = f"redis://127.0.0.1:{free_port()}/0"
    base = live_server(create_orchestrator_app(settings("unused", tmp_path, redis_url=closed, redis_timeout_s=1.0)))
    started = time.monotonic()
    ready = httpx.get(f"{base}/readyz", timeout=10)
    assert ready.status_code == 503 and "Redis at" in ready.json()["reason"]
    for resp in (
        httpx.post(f"{base}/v1/episodes", json={"task": TASK, "mode": "expert"}, timeout=10),
        httpx.get(f"{base}/v1/episodes/abc", timeout=10),
        httpx.post(f"{base}/v1/evaluations", json={"modes": ["expert"], "tasks": "seeds:3-3"}, timeout=10),
    ):
        assert resp.status_code == 503, resp.text
        assert closed in resp.json()["error"] and "unavailable" in resp.json()["error"]
    assert httpx.get(f"{base}/healthz").status_code == 200  # alive, just not ready
    assert time.monotonic() - started < 10


def test_a_full_queue_is_a_503_with_retry_after(live_server, sim, prefix, tmp_path) -> None:
    app = create_orchestrator_app(settings(prefix, tmp_path, episode_workers=1, max_pending_episodes=1), sim=sim)
    base = live_server(app)
    answers = [httpx.post(f"{base}/v1/episodes", json={"task": TASK, "mode": "random", "seed": 3, "max_steps": 10})
               for _ in range(4)]
    busy = [r for r in answers if r.status_code == 503]
    assert busy and all(r.headers["retry-after"] and "waiting" in r.json()["error"] for r in busy)
    for resp in answers:
        if resp.status_code == 202:
            assert wait_done(base, "episodes", resp.json()["episode_id"])["status"] == "completed"


def test_shutdown_records_unfinished_episodes_as_failed(sim, prefix, tmp_path) -> None:
    from tests.helpers import serve_app

    app = create_orchestrator_app(settings(prefix, tmp_path, episode_workers=1), sim=SlowSim(sim, 0.2))
    with serve_app(app) as base:
        ids = [start_episode(base, mode="random", seed=3, max_steps=10) for _ in range(2)]
        while not httpx.get(f"{base}/v1/episodes/{ids[0]}").json()["steps"]:
            time.sleep(0.01)
    store = EpisodeStore(REDIS_URL, prefix=prefix)
    first, second = (store.get_episode(i) for i in ids)
    assert first["status"] == "failed" and "shut down" in first["reason"] and first["steps"]
    assert first["num_steps"] < 10
    assert second["status"] == "failed" and "before the episode started" in second["reason"]


def test_orchestrator_settings_from_the_environment(monkeypatch) -> None:
    from services.common.settings import SettingsError, load_settings

    monkeypatch.setenv("REFLECTVLM_ORCH_SIM_URLS", "http://127.0.0.1:8001, http://127.0.0.1:8004/")
    monkeypatch.setenv("REFLECTVLM_ORCH_DYNAMICS_URL", "")
    loaded = load_settings(OrchestratorSettings)
    assert loaded.sim_urls == ["http://127.0.0.1:8001", "http://127.0.0.1:8004"]
    assert loaded.dynamics_url is None and loaded.port == 8000 and loaded.episode_workers == 2
    assert loaded.zero_shot_base_url() == "http://127.0.0.1:8002/v1"
    monkeypatch.setenv("REFLECTVLM_ORCH_SIM_URLS", '["http://a:1"]')
    assert load_settings(OrchestratorSettings).sim_urls == ["http://a:1"]
    monkeypatch.setenv("REFLECTVLM_ORCH_REDIS_URL", "localhost:6379")
    with pytest.raises(SettingsError, match="REFLECTVLM_ORCH_REDIS_URL: got 'localhost:6379'"):
        load_settings(OrchestratorSettings)


def test_service_call_metrics_count_outcomes_and_retries() -> None:
    from prometheus_client import CollectorRegistry

    from orchestrator.clients import CallMetrics, HttpSimClient, ServiceError
    from services.common.schemas import TaskSpec

    registry = CollectorRegistry()
    dead = HttpSimClient([f"http://127.0.0.1:{free_port()}"], retries=2, backoff=0.0, metrics=CallMetrics(registry))
    with pytest.raises(ServiceError, match="gave up after 3 attempts"):
        dead.describe(TaskSpec(seed=3))
    dead.close()
    assert registry.get_sample_value("reflectvlm_orch_service_call_retries_total",
                                     {"service": "sim", "path": "/v1/describe"}) == 2
    assert registry.get_sample_value("reflectvlm_orch_service_call_seconds_count",
                                     {"service": "sim", "path": "/v1/describe", "outcome": "unavailable"}) == 1


def test_running_records_of_a_replica_without_a_lease_are_marked_interrupted(live_server, sim, prefix, tmp_path):
    """A replica that died (kill -9) left records running: a live one ends them as it
    starts; a record of a replica that holds its lease stays running."""
    store = EpisodeStore(REDIS_URL, prefix=prefix)
    dead, alive = "gone-host:4242:dead", "other-host:7:alive"
    store.renew_lease(alive, 60)
    for ident, replica in (("ep-dead", dead), ("ep-alive", alive)):
        store.save_episode(ident, {"episode_id": ident, "status": "running", "replica": replica, "steps": []})
    store.save_evaluation("ev-dead", {"evaluation_id": "ev-dead", "status": "running", "replica": dead})
    assert set(store.running_records()) == {("episode", "ep-dead"), ("episode", "ep-alive"),
                                            ("evaluation", "ev-dead")}
    base = live_server(create_orchestrator_app(settings(prefix, tmp_path, replica_lease_s=3), sim=sim))
    deadline = time.monotonic() + 10
    while store.get_episode("ep-dead")["status"] == "running" or store.get_evaluation("ev-dead")["status"] == "running":
        assert time.monotonic() < deadline, "the dead replica's records were not marked"
        time.sleep(0.05)
    for doc in (store.get_episode("ep-dead"), store.get_evaluation("ev-dead")):
        assert doc["status"] == "interrupted" and dead in doc["reason"] and doc["finished_at"], doc
    assert store.get_episode("ep-alive")["status"] == "running"
    assert set(store.running_records()) == {("episode", "ep-alive")}

    resp = httpx.post(f"{base}/v1/evaluations/nope/resume")
    assert resp.status_code == 404 and "nope" in resp.json()["error"]
    store.save_evaluation("ev-alive", {"evaluation_id": "ev-alive", "status": "running", "replica": alive})
    resp = httpx.post(f"{base}/v1/evaluations/ev-alive/resume")
    assert resp.status_code == 409 and alive in resp.json()["error"], resp.text
    store.close()


def test_a_shutdown_interrupts_an_evaluation_and_another_replica_resumes_it(sim, prefix, tmp_path) -> None:
    from tests.helpers import serve_app

    body = {"modes": ["random"], "tasks": "seeds:3-8", "seeds": 1, "max_steps": 6, "concurrency": 1}
    app = create_orchestrator_app(settings(prefix, tmp_path), sim=SlowSim(sim, 0.05))
    with serve_app(app) as base:
        created = httpx.post(f"{base}/v1/evaluations", json=body).json()
        run_dir = tmp_path / "runs" / "evaluations" / created["evaluation_id"]
        while not (run_dir / "results.jsonl").exists():
            time.sleep(0.02)
    store = EpisodeStore(REDIS_URL, prefix=prefix)
    doc = store.get_evaluation(created["evaluation_id"])
    assert doc["status"] == "interrupted" and "/resume" in doc["reason"], doc
    finished = doc["summary"]["modes"]["random"]["episodes"]
    assert 1 <= finished < 6 and doc["summary"]["episodes_unrun"] == 6 - finished

    with serve_app(create_orchestrator_app(settings(prefix, tmp_path), sim=sim)) as other:
        resp = httpx.post(f"{other}/v1/evaluations/{created['evaluation_id']}/resume")
        assert resp.status_code == 202 and resp.json()["status"] == "running", resp.text
        done = wait_done(other, "evaluations", created["evaluation_id"])
    assert done["status"] == "completed" and done["resumes"] == 1, done
    assert done["summary"]["episodes_run_now"] == 6 - finished and done["summary"]["modes"]["random"]["completed"] == 6
    lines = (run_dir / "results.jsonl").read_text().splitlines()
    assert len(lines) == 6 and len({json.loads(line)["task"]["seed"] for line in lines}) == 6
    store.close()
