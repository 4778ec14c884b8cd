"""End to end: every service as a real process on loopback (``reflectvlm up``'s Stack:
two sim workers, the VLM server with the shipped models/vlm-default, the orchestrator
API over the real Redis), one short episode in each planner mode through the REST
API, the records and filmstrips read back, and a small batch evaluation."""

from __future__ import annotations

import importlib.util
import os
import time
import uuid

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402

from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import Stack, redis_answers  # noqa: E402

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
TASK = {"seed": 1000005}  # the first evaluation board (5 pieces)
MAX_STEPS = 3
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

MODES = {  # mode -> extra request fields
    "expert": {},
    "random": {"seed": 1},
    "propose": {},
    "reflect-sim": {"horizon": 2},
    "mcts": {"mcts_iterations": 3},
}
if importlib.util.find_spec("orchestrator.planners.zero_shot") is not None:
    MODES["zero-shot"] = {}  # against the VLM server's own /v1/chat/completions

pytestmark = pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")


@pytest.fixture(scope="module")
def stack(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    prefix = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    env = {
        "REFLECTVLM_ORCH_REDIS_PREFIX": prefix,
        "REFLECTVLM_ORCH_RUNS_DIR": str(tmp / "runs"),
        "REFLECTVLM_ORCH_EPISODE_WORKERS": "3",
        "REFLECTVLM_VLM_TORCH_THREADS": "1",
        "REFLECTVLM_VLM_CHECKPOINT": "models/vlm-default",
    }
    with Stack(sim_workers=2, port_base=0, redis_url=REDIS_URL, log_dir=tmp / "logs", env=env,
               ready_timeout=120) as running:
        yield running
    EpisodeStore(REDIS_URL, prefix=prefix).clear()


def wait_done(url: str, timeout: float = 120.0) -> dict:
    deadline = time.monotonic() + timeout
    while (doc := httpx.get(url, timeout=10).json())["status"] == "running":
        assert time.monotonic() < deadline, f"{url} still running after {timeout}s: {doc}"
        time.sleep(0.1)
    return doc


def test_every_mode_runs_an_episode_through_the_api(stack) -> None:
    api = stack.urls["orchestrator"]
    ids = {}
    for mode, extra in MODES.items():
        resp = httpx.post(f"{api}/v1/episodes", timeout=10,
                          json={"task": TASK, "init_seed": 0, "mode": mode, "max_steps": MAX_STEPS, **extra})
        assert resp.status_code == 202, resp.text
        ids[mode] = resp.json()["episode_id"]

    for mode, episode_id in ids.items():
        record = wait_done(f"{api}/v1/episodes/{episode_id}")
        assert record["status"] == "completed", (mode, record.get("reason"))
        assert record["mode"] == mode and 1 <= record["num_steps"] <= MAX_STEPS
        for step in record["steps"]:
            assert isinstance(step["action"], str) and isinstance(step["executed"], bool) and step["timings"]
        if mode in ("propose", "reflect-sim", "mcts"):
            assert record["model_versions"]["vlm"].startswith("vlm-default"), record["model_versions"]
        if mode == "zero-shot":  # answered by the VLM server's OpenAI-compatible route
            assert record["model_versions"].get("zero_shot"), record["model_versions"]
        if mode == "reflect-sim":
            first = record["steps"][0]
            assert 1 <= len(first["plan"]) <= 2 and first["imagined"]
        strip = httpx.get(f"{api}/v1/episodes/{episode_id}/filmstrip.png", timeout=30)
        assert strip.status_code == 200 and strip.content.startswith(PNG_MAGIC), (mode, strip.text[:200])

    resp = httpx.post(f"{api}/v1/evaluations", timeout=10,
                      json={"modes": ["expert"], "tasks": "seeds:3-3", "seeds": 1, "max_steps": 20})
    assert resp.status_code == 202, resp.text
    evaluation = wait_done(f"{api}/v1/evaluations/{resp.json()['evaluation_id']}")
    assert evaluation["status"] == "completed", evaluation
    assert evaluation["summary"]["modes"]["expert"]["success_rate"] == 100.0
