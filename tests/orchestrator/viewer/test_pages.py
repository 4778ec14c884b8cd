"""The episode viewer's pages over real run directories (TestClient): the list with its
chart, an evaluation's episodes with filters, one episode with its steps, frames and
candidates, live news of a running evaluation, and 404 pages for what is not there."""

from __future__ import annotations

import json
import re
import shutil

import pytest
from fastapi.testclient import TestClient

from orchestrator.cli import main
from orchestrator.viewer.app import create_viewer_app
from orchestrator.viewer.catalog import (
    DirectoryCatalog,
    NotARunDirectory,
    ResultsFile,
    failure_cause,
    parse_episode_key,
)
from orchestrator.viewer.charts import success_chart_svg

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


@pytest.fixture
def client(run_root):
    return TestClient(create_viewer_app(run_root))


def embedded_record(html: str) -> dict:
    found = re.search(r'<script id="record" type="application/json">(.*?)</script>', html, re.S)
    assert found, "the episode page embeds its record"
    return json.loads(found.group(1))


def test_the_list_shows_each_evaluation_with_its_success_and_a_chart(client):
    page = client.get("/ui")
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert 'href="/ui/evaluations/eval-a"' in page.text
    assert "expert <b>100.0</b>" in page.text  # the expert solves both boards
    assert "completed" in page.text  # evaluate() wrote its plan, then how it ended
    chart = client.get("/ui/chart.svg", params={"ids": ["eval-a"]})
    assert chart.headers["content-type"].startswith("image/svg+xml")
    assert chart.text.count("<rect x=") >= 2 + 1  # a bar per mode, and the legend's swatch
    assert "expert: 100.0 %" in chart.text
    listed = client.get("/ui/evaluations.json").json()
    assert listed[0]["id"] == "eval-a" and listed[0]["episodes_done"] == listed[0]["episodes_total"] == 4


def test_the_chart_draws_every_mode_of_every_evaluation_compared():
    svg = success_chart_svg([("a", {"propose": 40.0, "reflect-sim": 45.0}), ("b", {"propose": 50.0})])
    assert svg.count("<title>") == 3
    assert "a reflect-sim: 45.0 %" in svg and "b propose: 50.0 %" in svg
    assert "no finished episodes yet" in success_chart_svg([])


def test_an_evaluation_lists_its_episodes_and_filters_by_mode_and_outcome(client):
    page = client.get("/ui/evaluations/eval-a")
    assert page.status_code == 200
    links = re.findall(r'href="/ui/evaluations/eval-a/episodes/([^"]+)"', page.text)
    assert sorted(links) == ["expert_3_0", "expert_5_0", "reflect-sim_3_0", "reflect-sim_5_0"]
    only = client.get("/ui/evaluations/eval-a", params={"mode": "expert", "outcome": "success"})
    assert sorted(re.findall(r'/episodes/([^"]+)"', only.text)) == ["expert_3_0", "expert_5_0"]
    failures = client.get("/ui/evaluations/eval-a", params={"mode": "reflect-sim", "outcome": "failure"})
    # the tiny untrained VLM solves nothing: each failure says why
    assert len(re.findall(r'/episodes/reflect-sim', failures.text)) == 2
    assert "step limit" in failures.text or "said done before the goal" in failures.text


def test_an_episode_page_carries_its_steps_candidates_plan_and_frames(client):
    page = client.get("/ui/evaluations/eval-a/episodes/reflect-sim_3_0")
    assert page.status_code == 200
    record = embedded_record(page.text)
    assert record["mode"] == "reflect-sim" and len(record["steps"]) >= 1
    step = record["steps"][0]
    assert 1 <= len(step["candidates"]) <= 3 and step["reflection_candidates"]
    probs = [c["prob"] for c in step["candidates"]]
    assert probs == sorted(probs, reverse=True) and 0 < sum(probs) <= 1 + 1e-3
    assert step["plan"] and step["imagined"]
    base = "/ui/evaluations/eval-a/episodes/reflect-sim_3_0"
    for name in ("goal", "obs_000", "obs_001", "future_000"):
        frame = client.get(f"{base}/frames/{name}.png")
        assert frame.status_code == 200 and frame.content.startswith(PNG_MAGIC), name
    assert client.get(f"{base}/filmstrip.png").content.startswith(PNG_MAGIC)
    assert client.get(f"{base}/record.json").json() == record
    assert f'href="{base}/filmstrip.png"' in page.text and f'href="{base}/record.json"' in page.text
    video = client.get(f"{base}/video.mp4")
    assert video.headers["content-type"] == "video/mp4" and video.content[4:8] == b"ftyp"
    assert f'<video id="video" src="{base}/video.mp4"' in page.text


@pytest.mark.parametrize("path, message", [
    ("/ui/evaluations/nope", "no evaluation 'nope'"),
    ("/ui/evaluations/nope/episodes/expert_3_0", "no evaluation 'nope'"),
    ("/ui/evaluations/eval-a/episodes/expert_99_0", "no episode 'expert_99_0'"),
    ("/ui/evaluations/eval-a/episodes/not-a-key", "no episode 'not-a-key'"),
    ("/ui/evaluations/eval-a/episodes/expert_3_0/frames/obs_999.png", "no frame 'obs_999'"),
    ("/ui/evaluations/eval-a/episodes/expert_3_0/frames/..goal.png", "no frame '..goal'"),
    ("/ui/evaluations/eval-a/episodes/expert_99_0/video.mp4", "no video"),
    ("/ui/evaluations/eval-a?outcome=maybe", "outcome must be one of success, failure, running, got 'maybe'"),
    ("/ui/training/nope.png", "no training run 'nope'"),
])
def test_what_is_not_there_is_a_404_page_that_says_what(client, path, message):
    page = client.get(path)
    assert page.status_code == 404 and "text/html" in page.headers["content-type"]
    assert message in page.text.replace("&#39;", "'")
    assert "Traceback" not in page.text


def test_view_refuses_what_is_not_a_run_directory(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    assert main(["view", str(tmp_path / "empty")]) == 2
    assert "holds no evaluation" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "missing")]) == 2
    assert "is not a directory" in capsys.readouterr().err
    with pytest.raises(NotARunDirectory):
        DirectoryCatalog(tmp_path / "empty")


def test_a_running_evaluation_sends_its_new_episodes_and_progress(live_run):
    """A run directory being written: its plan says running (this process), results.jsonl
    grows by whole lines; the status poll sends what is new, a torn line waits."""
    live, lines, _ = live_run(1)
    client = TestClient(create_viewer_app(live))
    page = client.get("/ui/evaluations/live")
    assert 'class="state-running">running' in page.text and "setTimeout(poll" in page.text
    first = client.get("/ui/evaluations/live/status.json").json()
    assert first["evaluation"]["state"] == "running" and first["total"] == 1
    assert first["evaluation"]["episodes_done"] == 1 and first["evaluation"]["episodes_total"] == 4
    with open(live / "results.jsonl", "a") as f:
        f.write(lines[1] + "\n" + lines[2][: len(lines[2]) // 2])  # one whole line and a torn one
    news = client.get("/ui/evaluations/live/status.json", params={"since": 1}).json()
    assert news["total"] == 2 and [r["key"] for r in news["rows"]] == [parse_key(lines[1])]
    with open(live / "results.jsonl", "a") as f:
        f.write(lines[2][len(lines[2]) // 2:] + "\n")
    assert client.get("/ui/evaluations/live/status.json", params={"since": 2}).json()["total"] == 3


def parse_key(line: str) -> str:
    row = json.loads(line)
    return f"{row['mode']}_{row['task']['seed']}_{row['init_seed']}"


def test_a_results_file_rereads_when_replaced_and_keeps_the_last_line_of_an_episode(tmp_path):
    path = tmp_path / "results.jsonl"
    row = {"mode": "expert", "task": {"seed": 3}, "init_seed": 0, "status": "completed", "success": False}
    path.write_text(json.dumps(row) + "\n" + json.dumps({**row, "success": True}) + "\nnot json\n")
    results = ResultsFile(path)
    assert [r["success"] for r in results.rows().values()] == [True]
    path.write_text(json.dumps({**row, "init_seed": 1}) + "\n")  # smaller: a new file
    assert [r["init_seed"] for r in results.rows().values()] == [1]


def test_failure_causes_and_episode_keys():
    assert failure_cause({"status": "completed", "success": True, "steps": []}) is None
    assert failure_cause({"status": "completed", "success": False, "steps": [{"action": "done"}]}) == \
        "said done before the goal"
    assert failure_cause({"status": "completed", "success": False, "steps": [{"action": "pick up red"}] * 50}) == \
        "step limit"
    assert failure_cause({"status": "failed", "reason": "the sim worker gave up"}) == \
        "failed: the sim worker gave up"
    key = parse_episode_key("reflect-sim-unvisited_1000005_2")
    assert (key.mode, key.task_seed, key.init_seed) == ("reflect-sim-unvisited", 1000005, 2)
    assert parse_episode_key("expert_3") is None and parse_episode_key("_3_0") is None


def test_the_training_page_draws_the_curves_of_each_dagger_run(run_root, tmp_path):
    from tests.orchestrator.test_training_curves import write_training

    root = tmp_path / "runs"
    shutil.copytree(run_root / "eval-a", root / "eval-a")
    for k in (1, 2):
        write_training(root / "dagger-x" / f"iter_{k}" / "checkpoint", steps=12, scale=k)
    client = TestClient(create_viewer_app(root))
    page = client.get("/ui/training")
    assert page.status_code == 200 and 'src="/ui/training/dagger-x.png"' in page.text
    curve = client.get("/ui/training/dagger-x.png")
    assert curve.headers["content-type"] == "image/png" and curve.content.startswith(PNG_MAGIC)
    assert "eval-a" not in page.text.split("<main>")[1]  # an evaluation is not a training run
