"""Batch evaluation: results on disk, reruns skip finished episodes, failures recorded."""

from __future__ import annotations

import json

from orchestrator.cli import main
from orchestrator.clients import HttpSimClient
from orchestrator.evaluate import evaluate, load_results
from orchestrator.planners import create_planner
from services.sim_worker.simulator import Simulator

TASKS = [3, 5]


def test_in_process_evaluation_and_resume(tmp_path):
    sim = Simulator()
    summary = evaluate(["expert", "random"], TASKS, [0], lambda mode: create_planner(mode, sim=sim, seed=0),
                       lambda: sim, tmp_path, concurrency=1, progress=False)
    expert = summary["modes"]["expert"]
    assert expert["completed"] == 2 and expert["success_rate"] == 100.0
    assert summary["modes"]["random"]["completed"] == 2
    rows = load_results(tmp_path)
    assert len(rows) == 4 and all(r["status"] == "completed" for r in rows.values())
    again = evaluate(["expert"], TASKS, [0], lambda mode: create_planner(mode, sim=sim), lambda: sim, tmp_path,
                     progress=False)
    assert again["episodes_run_now"] == 0
    assert "| expert |" in (tmp_path / "results.md").read_text()


def test_unreachable_simulator_fails_episodes_with_a_reason_and_a_rerun_completes_them(tmp_path):
    dead = lambda: HttpSimClient("http://127.0.0.1:9", retries=1, backoff=0.01)  # noqa: E731
    summary = evaluate(["expert"], TASKS, [0], lambda mode: create_planner(mode, sim=dead()), dead, tmp_path,
                       progress=False)
    failures = summary["modes"]["expert"]["failures"]
    assert len(failures) == 2 and all("gave up" in f["reason"] for f in failures)
    sim = Simulator()
    summary = evaluate(["expert"], TASKS, [0], lambda mode: create_planner(mode, sim=sim), lambda: sim, tmp_path,
                       progress=False)
    assert summary["episodes_run_now"] == 2 and summary["modes"]["expert"]["success_rate"] == 100.0


def test_cli_eval_through_local_sim_worker_processes(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["eval", "--mode", "expert", "--tasks", "seeds:3-4", "--concurrency", "1", "--sim-workers", "1",
                 "--out", str(out), "--quiet"]) == 0
    printed = capsys.readouterr().out
    assert "| expert | 2 |" in printed
    summary = json.loads((out / "summary.json").read_text())
    assert summary["modes"]["expert"]["success_rate"] == 100.0
