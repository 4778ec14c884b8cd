"""The viewer inside the orchestrator: ``/ui`` over its records in Redis (real uvicorn on
loopback, real Redis under a prefix of its own): an episode started with POST
/v1/episodes, steps and frames from Redis; an evaluation started with POST
/v1/evaluations, episodes from its run directory."""

from __future__ import annotations

import re

import httpx
import pytest

from orchestrator.api import create_orchestrator_app
from orchestrator.up import redis_answers
from orchestrator.viewer.catalog import API_EPISODES
from tests.orchestrator.test_api import PNG_MAGIC, REDIS_URL, prefix, settings, sim, start_episode, wait_done  # noqa: F401

pytestmark = pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")


@pytest.fixture
def api(live_server, sim, prefix, tmp_path):  # noqa: F811
    return live_server(create_orchestrator_app(settings(prefix, tmp_path), sim=sim))


def test_episodes_and_evaluations_of_the_api_have_their_pages(api):
    episode_id = start_episode(api, mode="expert")
    assert wait_done(api, "episodes", episode_id)["success"] is True
    created = httpx.post(f"{api}/v1/evaluations", json={"modes": ["expert"], "tasks": "seeds:3-4", "seeds": 1,
                                                        "max_steps": 30, "filmstrips": 1, "video": True},
                         timeout=10).json()
    evaluation_id = created["evaluation_id"]
    assert wait_done(api, "evaluations", evaluation_id)["status"] == "completed"

    listing = httpx.get(f"{api}/ui", timeout=10)
    assert listing.status_code == 200
    assert f'href="/ui/evaluations/{API_EPISODES}"' in listing.text and f'href="/ui/evaluations/{evaluation_id}"' \
        in listing.text
    assert "expert <b>100.0</b>" in listing.text

    mine = httpx.get(f"{api}/ui/evaluations/{API_EPISODES}", timeout=10)
    assert f"/ui/evaluations/{API_EPISODES}/episodes/{episode_id}" in mine.text
    page = httpx.get(f"{api}/ui/evaluations/{API_EPISODES}/episodes/{episode_id}", timeout=10)
    assert page.status_code == 200 and '"mode": "expert"' in page.text
    base = f"{api}/ui/evaluations/{API_EPISODES}/episodes/{episode_id}"
    assert httpx.get(f"{base}/frames/goal.png", timeout=10).content.startswith(PNG_MAGIC)  # from Redis
    assert httpx.get(f"{base}/filmstrip.png", timeout=10).content.startswith(PNG_MAGIC)

    episodes = httpx.get(f"{api}/ui/evaluations/{evaluation_id}", timeout=10)
    keys = sorted(re.findall(rf'/ui/evaluations/{evaluation_id}/episodes/([^"]+)"', episodes.text))
    assert keys == ["expert_3_0", "expert_4_0"]
    assert "seeds:3-4" in episodes.text
    one = f"{api}/ui/evaluations/{evaluation_id}/episodes/expert_3_0"
    assert httpx.get(one, timeout=10).status_code == 200
    assert httpx.get(f"{one}/frames/obs_000.png", timeout=10).content.startswith(PNG_MAGIC)  # its run directory
    video = httpx.get(f"{one}/video.mp4", timeout=10)  # asked for with the evaluation
    assert video.headers["content-type"] == "video/mp4" and video.content[4:8] == b"ftyp"
    assert httpx.get(f"{api}/ui/evaluations/{evaluation_id}/episodes/expert_4_0/video.mp4",
                     timeout=10).status_code == 404  # only the first task keeps its frames
    refused = httpx.post(f"{api}/v1/evaluations", json={"modes": ["expert"], "video": True}, timeout=10)
    assert refused.status_code == 422 and "filmstrips" in refused.text
    missing = httpx.get(f"{api}/ui/evaluations/{API_EPISODES}/episodes/nope", timeout=10)
    assert missing.status_code == 404 and "no episode &#39;nope&#39;" in missing.text
