"""Stopping stops (issue 20, defect 3): SIGTERM to the orchestrator API and Ctrl-C
(SIGINT) to ``reflectvlm eval`` end a large evaluation within seconds, schedule
nothing new, write summary.json for exactly the finished episodes, never write an
unrun episode as a result, and a rerun (or a resume) runs the rest. Real processes."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import uuid
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402

from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import redis_answers  # noqa: E402
from tests.orchestrator.test_faults import (  # noqa: E402
    orchestrator_env,
    result_lines,
    slow_sim_url,  # noqa: F401 (a fixture)
    start_orchestrator,
    wait_for,
)

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
REPO = Path(__file__).resolve().parents[2]
MAX_STEPS = 20  # eval100 in about 25 s at concurrency 2


def _finished_exactly(run_dir: Path) -> tuple[list[dict], dict]:
    """The rows of results.jsonl (each a finished episode, each once) and summary.json."""
    rows = result_lines(run_dir)
    keys = [(r["mode"], r["task"]["seed"], r["init_seed"]) for r in rows]
    assert len(keys) == len(set(keys)), "an episode is in results.jsonl twice"
    assert all(r["status"] == "completed" for r in rows), {r["reason"] for r in rows if r["status"] != "completed"}
    summary = json.loads((run_dir / "summary.json").read_text())
    return rows, summary


@pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")
def test_sigterm_stops_the_orchestrator_during_an_evaluation_within_seconds(slow_sim_url, tmp_path) -> None:  # noqa: F811
    prefix = f"reflectvlm-stop-{uuid.uuid4().hex[:8]}"
    store = EpisodeStore(REDIS_URL, prefix=prefix)
    proc = start_orchestrator(orchestrator_env(REDIS_URL, prefix, tmp_path / "runs", slow_sim_url), tmp_path / "logs")
    try:
        resp = httpx.post(f"{proc.url}/v1/evaluations", json={"modes": ["random"], "tasks": "eval100", "seeds": 5,
                                                              "max_steps": 10, "concurrency": 2}, timeout=10)
        assert resp.status_code == 202, resp.text
        evaluation_id, run_dir = resp.json()["evaluation_id"], Path(resp.json()["run_dir"])
        wait_for(lambda: len(result_lines(run_dir)) >= 2, 60, "two finished episodes")

        proc.process.send_signal(signal.SIGTERM)
        sent = time.monotonic()
        try:
            proc.process.wait(15)
        except subprocess.TimeoutExpired:
            pytest.fail(f"the orchestrator did not exit within 15 s of SIGTERM "
                        f"({len(result_lines(run_dir))} rows in results.jsonl by then)")
        print(f"exited {time.monotonic() - sent:.1f} s after SIGTERM, code {proc.process.returncode}")

        rows, summary = _finished_exactly(run_dir)
        assert 2 <= len(rows) < 500
        random_mode = summary["modes"]["random"]
        assert random_mode["episodes"] == random_mode["completed"] == len(rows) and random_mode["failed"] == 0
        assert summary["stopped"] is True and summary["episodes_unrun"] == 500 - len(rows)
        record = store.get_evaluation(evaluation_id)
        assert record["status"] == "interrupted" and "resume" in record["reason"], record
        assert record["summary"]["modes"]["random"]["completed"] == len(rows)
    finally:
        proc.stop(timeout=15)
        store.clear()
        store.close()


def _eval_command(out: Path) -> list[str]:
    return [sys.executable, "-m", "orchestrator.cli", "eval", "--mode", "random", "--tasks", "eval100",
            "--max-steps", str(MAX_STEPS), "--seeds", "1", "--in-process", "--concurrency", "2", "--filmstrips", "0",
            "--quiet", "--out", str(out)]


def test_sigint_stops_cli_eval_and_a_rerun_completes_the_rest(tmp_path) -> None:
    out = tmp_path / "run"
    env = dict(os.environ, MUJOCO_GL="egl")
    # SIGINT as a terminal's Ctrl-C delivers it (a background child of a script would inherit it ignored)
    proc = subprocess.Popen(_eval_command(out), cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for(lambda: len(result_lines(out)) >= 2 or proc.poll() is not None, 60, "two finished episodes")
        assert proc.poll() is None, proc.stdout.read().decode()
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            pytest.fail(f"reflectvlm eval did not exit within 15 s of one SIGINT "
                        f"({len(result_lines(out))} rows in results.jsonl by then)")
        printed = proc.stdout.read().decode()
        print(f"exited {time.monotonic() - sent:.1f} s after SIGINT, code {proc.returncode}\n{printed[-800:]}")
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, printed
    rows, summary = _finished_exactly(out)
    assert 2 <= len(rows) < 100
    mode = summary["modes"]["random"]
    assert mode["episodes"] == mode["completed"] == len(rows) and summary["episodes_unrun"] == 100 - len(rows)
    assert "to resume" in printed and str(out) in printed, printed

    rerun = subprocess.run(_eval_command(out), cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert rerun.returncode == 0, rerun.stdout + rerun.stderr
    rows_after, summary_after = _finished_exactly(out)
    assert len(rows_after) == 100 and rows_after[: len(rows)] == rows  # the first run's rows stay, none run twice
    assert summary_after["episodes_run_now"] == 100 - len(rows) and summary_after["stopped"] is False

    # the same episodes as a run never stopped: one of each run, again in process
    from orchestrator.episode import run_episode
    from orchestrator.planners import create_planner
    from services.common.schemas import TaskSpec
    from services.sim_worker.simulator import Simulator

    sim = Simulator()
    for row in (rows[0], rows_after[-1]):
        again = run_episode(sim, create_planner("random", sim=sim, seed=0), TaskSpec(**row["task"]), row["init_seed"],
                            max_steps=MAX_STEPS).to_json()
        assert [s["action"] for s in again["steps"]] == [s["action"] for s in row["steps"]]
        assert again["success"] == row["success"]
    sim.close()


def test_a_terminal_ctrl_c_lets_the_episodes_on_local_sim_workers_finish(tmp_path) -> None:
    """Ctrl-C at a terminal reaches the whole foreground process group: the sim workers
    `reflectvlm eval` started must not die with it while its running episodes finish."""
    out = tmp_path / "run"
    command = [sys.executable, "-m", "orchestrator.cli", "eval", "--mode", "expert", "--tasks", "eval100",
               "--seeds", "1", "--concurrency", "2", "--sim-workers", "2", "--filmstrips", "0", "--quiet",
               "--out", str(out)]
    proc = subprocess.Popen(command, cwd=REPO, env=dict(os.environ, MUJOCO_GL="egl"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, start_new_session=True,  # a process group, as a shell makes
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        wait_for(lambda: len(result_lines(out)) >= 2 or proc.poll() is not None, 120, "two finished episodes")
        assert proc.poll() is None, proc.stdout.read().decode()
        at_signal = len(result_lines(out))
        os.killpg(proc.pid, signal.SIGINT)  # what the terminal does: every process of the group
        proc.wait(30)
        printed = proc.stdout.read().decode()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert proc.returncode == 130, printed
    rows, summary = _finished_exactly(out)
    assert len(rows) > at_signal, f"the episodes running at Ctrl-C did not finish: {printed[-600:]}"
    assert summary["stopped"] and summary["episodes_unrun"] == 100 - len(rows)
