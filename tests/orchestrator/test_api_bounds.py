"""Bounds on the orchestrator API's requests that cost work (issue 20, defect 2): an
evaluation's size is checked before its task set is built."""

from __future__ import annotations

import os
import resource
import time
import uuid

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402

from orchestrator.api import create_orchestrator_app  # noqa: E402
from orchestrator.settings import OrchestratorSettings  # noqa: E402
from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import redis_answers  # noqa: E402
from services.sim_worker.assembly.tasksets import task_set, task_set_size  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
needs_redis = pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")


def test_a_task_set_is_sized_without_being_built_and_a_limit_builds_only_its_prefix() -> None:
    assert task_set_size("seeds:0-20000000") == 20_000_001 and task_set_size("eval1000") == 1000
    assert task_set_size("train") == 1000
    started = time.perf_counter()
    assert task_set("seeds:0-20000000", limit=3) == [0, 1, 2]
    assert task_set("eval100000", limit=2) == task_set("eval2")
    assert time.perf_counter() - started < 1.0  # neither 20 M ints nor 100k boards were made
    with pytest.raises(ValueError, match="limit must be >= 0"):
        task_set("eval100", limit=-1)
    with pytest.raises(ValueError, match="unknown task set 'nope'"):
        task_set_size("nope")


@pytest.fixture
def api(live_server, tmp_path):
    prefix = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    sim = Simulator(cache_size=2)
    settings = OrchestratorSettings(port=0, redis_url=REDIS_URL, redis_prefix=prefix, runs_dir=str(tmp_path / "runs"),
                                    service_retries=0, max_evaluation_episodes=50)
    yield live_server(create_orchestrator_app(settings, sim=sim))
    EpisodeStore(REDIS_URL, prefix=prefix).clear()
    sim.close()


@needs_redis
def test_an_evaluation_larger_than_the_bound_is_refused_before_anything_is_built(api) -> None:
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    started = time.perf_counter()
    huge = httpx.post(f"{api}/v1/evaluations", json={"modes": ["random"], "tasks": "seeds:0-2000000"}, timeout=10)
    assert huge.status_code == 422, huge.text
    body = huge.json()
    assert "at most 50 episodes" in body["error"] and "REFLECTVLM_ORCH_MAX_EVALUATION_EPISODES" in body["error"]
    assert "2000001 tasks x 1 seeds x 1 modes" in body["error"]
    many = httpx.post(f"{api}/v1/evaluations", json={"modes": ["random", "expert"], "tasks": "eval30", "seeds": 2},
                      timeout=10)
    assert many.status_code == 422 and "asks for 120" in many.json()["error"]  # 30 x 2 x 2
    wide = httpx.post(f"{api}/v1/evaluations", json={"modes": ["random"], "tasks": "hard:0-2000000"}, timeout=10)
    assert wide.status_code == 422 and "scans at most 10000" in wide.json()["error"], wide.text  # no board made
    assert time.perf_counter() - started < 5.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss_before < 50_000  # kB: no list of 2 M seeds


@needs_redis
def test_a_limit_makes_a_huge_task_set_small_and_only_its_prefix_is_recorded(api) -> None:
    resp = httpx.post(f"{api}/v1/evaluations", json={"modes": ["random"], "tasks": "seeds:0-20000000", "limit": 1,
                                                      "max_steps": 2}, timeout=10)
    assert resp.status_code == 202, resp.text
    evaluation = resp.json()["evaluation_id"]
    deadline = time.monotonic() + 60
    while (doc := httpx.get(f"{api}/v1/evaluations/{evaluation}", timeout=10).json())["status"] == "running":
        assert time.monotonic() < deadline, doc
        time.sleep(0.1)
    assert doc["status"] == "completed" and doc["task_seeds"] == [0] and doc["episodes_total"] == 1, doc
