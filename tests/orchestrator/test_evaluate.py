"""Batch evaluation: results on disk, reruns skip finished episodes, failures recorded."""

from __future__ import annotations

import json
import os
import signal
import threading
import time

import pytest

from orchestrator.cli import main
from orchestrator.clients import HttpSimClient
from orchestrator.evaluate import evaluate, load_results, markdown_table, summarize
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


def test_summary_counts_revisions_reflections_and_episodes_at_the_step_limit():
    def row(seed, success, steps):
        return {"mode": "reflect-sim", "status": "completed", "init_seed": 0, "task": {"seed": seed},
                "success": success, "num_steps": len(steps), "num_pieces": 2, "time_s": {"vlm": 1.0}, "steps": steps}

    revised = {"proposed": "pick up red", "reflections": 2}
    kept = {"proposed": None, "reflections": 1}
    rows = [row(1, True, [revised, kept, kept]), row(2, False, [kept] * 4), row(3, False, [revised])]
    mode = summarize(rows, max_steps=4)["modes"]["reflect-sim"]
    assert mode["at_step_limit"] == 1  # task 2; task 3 stopped early unsolved
    assert abs(mode["revised_per_step"] - 2 / 8) < 1e-9 and abs(mode["reflections_per_step"] - 10 / 8) < 1e-9
    line = markdown_table({"modes": {"reflect-sim": mode}}).splitlines()[2]
    assert "| 1 | 0.250 |" in line
    # a summary written before these figures still renders
    old = {k: v for k, v in mode.items() if k not in ("at_step_limit", "revised_per_step")}
    assert "| - | - |" in markdown_table({"modes": {"reflect-sim": old}})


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


def test_a_vlm_server_that_dies_mid_evaluation_fails_the_rest_with_a_reason_and_a_rerun_completes(tmp_path):
    """A real VLM server process is killed as the second episode starts: that
    episode and those after it are recorded as failed with the reason, the
    evaluation finishes; a rerun against a new server completes only those."""
    from orchestrator.clients import HttpPolicyClient
    from orchestrator.processes import start_service
    from tests.fixtures import save_tiny_vlm

    checkpoint = save_tiny_vlm(tmp_path / "tiny")
    env = {"REFLECTVLM_VLM_CHECKPOINT": str(checkpoint), "REFLECTVLM_VLM_TORCH_THREADS": "1"}
    sim = Simulator(cache_size=4)
    tasks = [3, 5, 6, 7]
    out = tmp_path / "run"

    server = start_service("vlm-server", extra_env=env, timeout=120)
    episodes_started = {"n": 0}

    class DiesAtTheSecondEpisode(HttpPolicyClient):
        def propose(self, request):
            if not request.history:  # the first step of an episode
                episodes_started["n"] += 1
                if episodes_started["n"] == 2:
                    server.stop()
            return super().propose(request)

    def make_planner(mode):
        return create_planner(mode, sim=sim, policy=DiesAtTheSecondEpisode(server.url, retries=1, backoff=0.01))

    try:
        summary = evaluate(["propose"], tasks, [0], make_planner, lambda: sim, out, max_steps=3, progress=False)
    finally:
        server.stop()
    propose = summary["modes"]["propose"]
    assert propose["completed"] == 1 and propose["failed"] == 3
    assert all("gave up after 2 attempts" in f["reason"] for f in propose["failures"])

    server = start_service("vlm-server", extra_env=env, timeout=120)
    try:
        again = evaluate(["propose"], tasks, [0],
                         lambda mode: create_planner(mode, sim=sim, policy=HttpPolicyClient(server.url)),
                         lambda: sim, out, max_steps=3, progress=False)
    finally:
        server.stop()
        sim.close()
    assert again["episodes_run_now"] == 3
    assert again["modes"]["propose"]["completed"] == 4 and again["modes"]["propose"]["failed"] == 0


def test_cli_eval_sends_the_orchestrators_service_token(tmp_path, monkeypatch, capsys):
    from services.common.settings import SimWorkerSettings
    from services.sim_worker.app import create_sim_app
    from tests.helpers import serve_app, wait_for_http

    monkeypatch.setenv("REFLECTVLM_ORCH_SERVICE_RETRIES", "0")
    with serve_app(create_sim_app(SimWorkerSettings(port=0, auth_token="s3cret"))) as url:
        wait_for_http(f"{url}/healthz")
        argv = ["eval", "--mode", "expert", "--tasks", "seeds:3-3", "--concurrency", "1", "--sim-url", url, "--quiet"]
        main([*argv, "--out", str(tmp_path / "without")])
        refused = json.loads((tmp_path / "without" / "summary.json").read_text())["modes"]["expert"]
        assert refused["failed"] == 1 and "401" in refused["failures"][0]["reason"]
        monkeypatch.setenv("REFLECTVLM_ORCH_SERVICE_AUTH_TOKEN", "s3cret")
        assert main([*argv, "--out", str(tmp_path / "with")]) == 0
        accepted = json.loads((tmp_path / "with" / "summary.json").read_text())["modes"]["expert"]
        assert accepted["success_rate"] == 100.0


class StopsAtEpisode:
    """A planner that calls ``action()`` as the ``n``-th episode (of all its copies)
    starts, and from then on takes ``delay`` s a step (a stop lands mid-episode)."""

    started = 0

    def __init__(self, planner, n, action, delay=0.5):
        self.planner, self.n, self.action, self.delay, self.slow = planner, n, action, delay, False

    @property
    def mode(self):
        return self.planner.mode

    def act(self, obs):
        if obs.step == 0:
            type(self).started += 1
            self.slow = type(self).started >= self.n
            if type(self).started == self.n:
                self.action()
        if self.slow:
            time.sleep(self.delay)
        return self.planner.act(obs)


def _stopping_run(tmp_path, action, n=2, **options):
    sim = Simulator()
    StopsAtEpisode.started = 0
    summary = evaluate(["expert"], [3, 5, 6, 7], [0],
                       lambda mode: StopsAtEpisode(create_planner(mode, sim=sim), n, action), lambda: sim, tmp_path,
                       progress=False, **options)
    return sim, summary


def _rows_once(out_dir):
    rows = [json.loads(line) for line in (out_dir / "results.jsonl").read_text().splitlines()]
    keys = [(r["task"]["seed"], r["init_seed"]) for r in rows]
    assert len(keys) == len(set(keys)) and all(r["status"] == "completed" for r in rows), rows
    return rows


def test_a_stop_starts_nothing_new_lets_the_running_episode_finish_and_a_rerun_runs_the_rest(tmp_path):
    stop = threading.Event()
    sim, summary = _stopping_run(tmp_path, stop.set, stop=stop, stop_grace_s=60)
    assert [r["task"]["seed"] for r in _rows_once(tmp_path)] == [3, 5]  # the second finished within the grace
    assert summary["stopped"] and summary["episodes_run_now"] == 2 and summary["episodes_unrun"] == 2
    assert summary["modes"]["expert"]["episodes"] == 2 and summary["modes"]["expert"]["failed"] == 0
    assert json.loads((tmp_path / "summary.json").read_text())["modes"] == summary["modes"]
    again = evaluate(["expert"], [3, 5, 6, 7], [0], lambda mode: create_planner(mode, sim=sim), lambda: sim, tmp_path,
                     progress=False)
    assert again["episodes_run_now"] == 2 and not again["stopped"] and again["modes"]["expert"]["completed"] == 4
    assert len(_rows_once(tmp_path)) == 4


def test_past_the_grace_a_stop_cuts_the_running_episode_at_a_step_and_writes_nothing_of_it(tmp_path):
    stop = threading.Event()
    _, summary = _stopping_run(tmp_path, stop.set, stop=stop, stop_grace_s=0)
    assert [r["task"]["seed"] for r in _rows_once(tmp_path)] == [3]
    assert summary["stopped"] and summary["episodes_run_now"] == 1 and summary["episodes_unrun"] == 3


def test_a_keyboard_interrupt_cuts_at_once_writes_the_summary_and_is_raised_again(tmp_path):
    # Python's own Ctrl-C handler, also where pytest was started as a background job (SIGINT inherited ignored)
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):  # as a second Ctrl-C arrives: in the main thread
            _stopping_run(tmp_path, lambda: os.kill(os.getpid(), signal.SIGINT))
    finally:
        signal.signal(signal.SIGINT, previous)
    assert [r["task"]["seed"] for r in _rows_once(tmp_path)] == [3]
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["stopped"] and summary["modes"]["expert"]["episodes"] == 1 and summary["episodes_unrun"] == 3


def test_a_torn_last_line_is_dropped_before_new_rows_are_appended(tmp_path):
    sim = Simulator()
    evaluate(["expert"], [3], [0], lambda mode: create_planner(mode, sim=sim), lambda: sim, tmp_path, progress=False)
    path = tmp_path / "results.jsonl"
    whole = path.read_text()
    path.write_text(whole + whole[:40])  # a crash in the middle of writing the next row
    evaluate(["expert"], [3, 5], [0], lambda mode: create_planner(mode, sim=sim), lambda: sim, tmp_path,
             progress=False)
    assert [r["task"]["seed"] for r in _rows_once(tmp_path)] == [3, 5]
