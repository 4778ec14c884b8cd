"""Stopping stops, for the commands beside ``eval`` (issue 20): SIGINT or SIGTERM to
``reflectvlm collect``, ``collect-transitions``, ``train-vlm`` and ``dagger``, real
processes and real signals. Each exits with 128 + signum and says how to resume,
leaves nothing unfinished written as finished, and the same command afterwards
completes the job (train-vlm: to the weights of a run never stopped)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from tests.orchestrator.dagger_helpers import REDIS_DB_URL, needs_redis, settings_for  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
CLI = [sys.executable, "-m", "orchestrator.cli"]


def start(args: list[str], env: dict[str, str] | None = None, group: bool = False) -> subprocess.Popen:
    """``reflectvlm ARGS`` with SIGINT as a terminal delivers it (a background child of a
    script would inherit it ignored); ``group``: in a process group of its own, as a shell makes."""
    return subprocess.Popen([*CLI, *args], cwd=REPO, env=dict(os.environ, MUJOCO_GL="egl", **(env or {})),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, start_new_session=group,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def stop_when(proc: subprocess.Popen, ready: Callable[[], bool], signals: list[signal.Signals], timeout: float = 60,
              exit_within: float = 30, group: bool = False) -> tuple[int, str]:
    """Once ``ready()``, send ``signals`` (0.2 s apart; to the process group with
    ``group``, as a terminal's Ctrl-C); the exit code and what it printed."""
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert proc.poll() is None, f"exited before the signal: {proc.stdout.read()}"
            assert time.monotonic() < deadline, "timed out waiting to send the signal"
            time.sleep(0.05)
        sent = time.monotonic()
        for sig in signals:
            os.killpg(proc.pid, sig) if group else proc.send_signal(sig)
            time.sleep(0.2)
        try:
            proc.wait(exit_within)
        except subprocess.TimeoutExpired:
            pytest.fail(f"did not exit within {exit_within} s of {[s.name for s in signals]}")
        print(f"exited {time.monotonic() - sent:.1f} s after the first signal, code {proc.returncode}")
        return proc.returncode, proc.stdout.read()
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL) if group else proc.kill()
            proc.wait()


def rerun(args: list[str], env: dict[str, str] | None = None, timeout: float = 120) -> str:
    done = subprocess.run([*CLI, *args], cwd=REPO, env=dict(os.environ, MUJOCO_GL="egl", **(env or {})),
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, done.stdout + done.stderr
    return done.stdout + done.stderr


def finished_episodes(episodes: Path) -> dict[str, dict]:
    """Every episode JSON (each must be whole: written last and atomically)."""
    records = {p.stem: json.loads(p.read_text()) for p in sorted(episodes.glob("*.json"))}
    assert all(r["num_steps"] == len(r["steps"]) >= 1 for r in records.values())
    return records


def resume_line(printed: str, command: str) -> str:
    lines = [line for line in printed.splitlines() if "resume with: " in line]
    assert len(lines) == 1, printed
    assert lines[0].split("resume with: ", 1)[1].startswith(f"reflectvlm {command} "), lines[0]
    return lines[0]


# ------------------------------------------------------------------------ collect


COLLECT = ["collect", "--tasks", "seeds:3-8", "--inits", "1", "--workers", "2", "--horizon", "3", "--image-size",
           "48", "--max-steps", "4", "--quiet"]


def test_ctrl_c_at_a_terminal_stops_collect_after_the_running_episodes_and_a_rerun_collects_the_rest(tmp_path):
    out = tmp_path / "data"
    args = [*COLLECT, "--out", str(out)]
    proc = start(args, group=True)
    code, printed = stop_when(proc, lambda: len(list((out / "episodes").glob("*.json"))) >= 2, [signal.SIGINT],
                              group=True)  # the whole group, the worker processes too: they must not die of it
    assert code == 130, printed
    assert "Traceback" not in printed and "KeyboardInterrupt" not in printed, printed
    first = finished_episodes(out / "episodes")
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["stopped"] and manifest["episodes"] == manifest["episodes_new"] == len(first) < 6
    assert manifest["episodes_unrun"] == 6 - len(first) and manifest["episodes_failed"] == 0
    examples = json.loads((out / "llava.json").read_text())
    assert {f"{e['task']}_{e['init_seed']}" for e in examples} == set(first)  # the finished episodes' only
    assert f"stopped: {len(first)} episode(s) finished now" in printed
    assert resume_line(printed, "collect").endswith("(finished episodes are skipped)")

    again = rerun(args)
    assert f"skipped {len(first)} already complete" in again
    manifest = json.loads((out / "manifest.json").read_text())
    assert not manifest["stopped"] and manifest["episodes"] == 6 and manifest["episodes_new"] == 6 - len(first)
    after = finished_episodes(out / "episodes")
    assert all(after[name] == record for name, record in first.items())  # kept, not run again


def test_a_second_sigterm_cuts_collect_transitions_at_once_and_a_rerun_completes_it(tmp_path):
    out = tmp_path / "transitions"
    # episodes long enough (30 steps, about a second) that the second signal, 0.2 s after the first, finds
    # them running on a fast idle machine too: with 4 steps they could all end in between
    args = ["collect-transitions", "--tasks", "seeds:3-8", "--p", "0.5", "--workers", "2", "--image-size", "48",
            "--max-steps", "30", "--quiet", "--out", str(out)]
    code, printed = stop_when(start(args), lambda: len(list((out / "p0.5" / "episodes").glob("*.json"))) >= 2,
                              [signal.SIGTERM, signal.SIGTERM])
    assert code == 143, printed
    assert "SIGTERM again: cutting the running episodes now" in printed and "Traceback" not in printed, printed
    assert "cut: the running episodes left no record" in printed and "not written this time" in printed
    resume_line(printed, "collect-transitions")
    first = finished_episodes(out / "p0.5" / "episodes")
    assert len(first) < 6 and not (out / "manifest.json").exists() and not (out / "transitions.jsonl").exists()

    rerun(args)
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["episodes"] == 6 and manifest["episodes_skipped"] == len(first) and not manifest["stopped"]
    assert manifest["transitions"] == sum(r["num_steps"] for r in finished_episodes(out / "p0.5" / "episodes").values())


# ---------------------------------------------------------------------- train-vlm


def test_sigint_stops_train_vlm_with_a_resume_point_and_the_rerun_ends_at_the_uninterrupted_weights(tmp_path):
    from safetensors.torch import load_file

    from services.vlm_server.train import TrainConfig, train
    from tests.vlm_server.test_train import SPEC, write_dataset

    data = write_dataset((tmp_path / "data").mkdir() or tmp_path / "data")  # 6 training examples
    out = tmp_path / "stopped"
    spec = [arg for key, value in SPEC.items() for arg in ("--spec", f"{key}={value}")]
    args = ["train-vlm", "--data", str(data), "--out", str(out), "--epochs", "20", "--batch-size", "2",
            "--threads", "1", "--eval-states", "2", "--checkpoint-every", "3", "--quiet", *spec]
    code, printed = stop_when(start(args), lambda: (out / "resume" / "progress.json").exists(), [signal.SIGINT])
    assert code == 130, printed
    found = re.search(r"stopped at step (\d+) of 60; resume with: reflectvlm train-vlm ", printed)
    assert found, printed
    step = int(found.group(1))
    assert json.loads((out / "resume" / "progress.json").read_text())["step"] == step < 60
    assert not (out / "training_record.json").exists() and not (out / "model.safetensors").exists()

    rerun(args)
    record = json.loads((out / "training_record.json").read_text())
    assert record["steps"] == 60 and not (out / "resume").exists()
    straight = tmp_path / "straight"
    train(TrainConfig(data=[str(data)], out=str(straight), epochs=20, batch_size=2, spec=SPEC, threads=1,
                      eval_examples=2, checkpoint_every=3), progress=False)
    a, b = load_file(str(straight / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert a.keys() == b.keys()
    # as the resume test of services/vlm_server/train.py: a lost or repeated step moves weights by about lr (1e-3)
    differ = {k: float(((a[k].float() - b[k].float()).abs() - 2e-3 * a[k].float().abs()).max()) for k in a}
    assert max(differ.values()) < 1e-5, {k: v for k, v in differ.items() if v >= 1e-5}


# ------------------------------------------------------------------------- dagger


@needs_redis
def test_sigterm_stops_dagger_in_training_at_a_resume_point_and_the_same_command_finishes_the_run(
        tmp_path, checkpoint, tok):
    run = tmp_path / "run"
    args = ["dagger", "--out", str(run), "--init", str(checkpoint), "--trajectories", "2", "--workers", "1",
            "--tasks", "seeds:3-8", "--init-seeds", "2", "--max-steps", "3", "--image-size", "64", "--horizon", "2",
            "--epochs", "15", "--batch-size", "2", "--lr", "1e-3", "--checkpoint-every", "3", "--eval-examples", "2",
            "--eval-tasks", "1", "--eval-max-steps", "1", "--eval-modes", "propose", "--queue", f"dagger-{tok}",
            "--redis-url", REDIS_DB_URL, "--quiet"]
    env = settings_for(tok, heartbeat_ttl_s=5).to_env()
    resume = run / "iter_1" / "checkpoint" / "resume"
    code, printed = stop_when(start(args, env), lambda: (resume / "progress.json").exists(), [signal.SIGTERM],
                              timeout=120)
    assert code == 143, printed
    found = re.search(r"stopped in iteration 1, phase train: at step (\d+) of (\d+), resume point in (\S+); "
                      r"resume with: reflectvlm dagger ", printed)
    assert found and found.group(3) == str(resume), printed
    step, total = int(found.group(1)), int(found.group(2))
    assert json.loads((resume / "progress.json").read_text())["step"] == step < total
    state = json.loads((run / "state.json").read_text())
    assert state["status"] == "interrupted" and "phase train" in state["error"]
    assert list(state["iterations"]["1"]["phases"]) == ["enqueue", "rollouts", "aggregate"]
    assert not (run / "iter_1" / "checkpoint" / "training_record.json").exists()

    rerun(args, env, timeout=180)
    state = json.loads((run / "state.json").read_text())
    assert state["status"] == "completed" and list(state["iterations"]["1"]["phases"]) == [
        "enqueue", "rollouts", "aggregate", "train", "reload", "evaluate"]
    assert state["iterations"]["1"]["phases"]["train"]["steps"] == total and not resume.exists()
