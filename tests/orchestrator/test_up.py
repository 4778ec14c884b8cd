"""``reflectvlm up``'s Stack: real child processes on loopback, all stopped at the end;
Redis reused when one answers, started (and stopped) when none does."""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time
import uuid

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402

from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import Stack, StackError, redis_answers  # noqa: E402
from tests.helpers import free_port  # noqa: E402

REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False  # (Stack.stop waits on every child, so none is left a zombie)


@pytest.fixture
def prefix():
    name = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    yield name
    EpisodeStore(REDIS_URL, prefix=name).clear()


@pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")
def test_stack_reuses_the_running_redis_serves_episodes_and_stops_everything(tmp_path, prefix) -> None:
    stack = Stack(sim_workers=2, port_base=0, redis_url=REDIS_URL, vlm=False, log_dir=tmp_path / "logs",
                  env={"REFLECTVLM_ORCH_REDIS_PREFIX": prefix, "REFLECTVLM_ORCH_RUNS_DIR": str(tmp_path / "runs")})
    with stack:
        assert not stack.redis_started
        assert [e.name for e in stack.entries] == ["redis", "sim-worker", "sim-worker", "orchestrator"]
        assert stack.entries[0].process is None and "already running" in stack.entries[0].note
        assert len(stack.urls["sim_workers"]) == 2 and stack.urls["vlm_server"] is None
        for url in [*stack.urls["sim_workers"], stack.urls["orchestrator"]]:
            assert httpx.get(f"{url}/readyz", timeout=5).status_code == 200
        api = stack.urls["orchestrator"]
        created = httpx.post(f"{api}/v1/episodes", json={"task": {"seed": 3}, "mode": "expert"}, timeout=10)
        episode_id = created.json()["episode_id"]
        deadline = time.monotonic() + 30
        while (record := httpx.get(f"{api}/v1/episodes/{episode_id}").json())["status"] == "running":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert record["status"] == "completed" and record["success"], record
        table = stack.table()
        assert "orchestrator" in table and stack.urls["orchestrator"] in table and "already running" in table
        pids = [p.process.pid for p in stack.processes]
        assert len(pids) == 3
    assert all(p.process.poll() is not None for p in stack.processes)
    assert all(gone(pid) for pid in pids)
    assert redis_answers(REDIS_URL)  # not ours: left running


@pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server is not installed")
def test_stack_starts_redis_when_none_answers_and_stops_it(tmp_path) -> None:
    url = f"redis://127.0.0.1:{free_port()}/0"
    assert not redis_answers(url)
    with Stack(sim_workers=1, port_base=0, redis_url=url, vlm=False, log_dir=tmp_path / "logs",
               env={"REFLECTVLM_ORCH_RUNS_DIR": str(tmp_path / "runs")}) as stack:
        assert stack.redis_started and redis_answers(url)
        redis_proc = stack.entries[0].process
        assert redis_proc is not None and redis_proc.name == "redis"
        # the orchestrator was pointed at it: it is ready only when its Redis answers
        assert httpx.get(f"{stack.urls['orchestrator']}/readyz", timeout=5).status_code == 200
    assert redis_proc.process.poll() is not None and not redis_answers(url)


def test_a_child_that_dies_is_reported_and_everything_stops(tmp_path) -> None:
    # the orchestrator exits at once on a bad setting: start fails naming it and stops the sim worker
    stack = Stack(sim_workers=1, port_base=0, redis_url=REDIS_URL, vlm=False, log_dir=tmp_path / "logs",
                  env={"REFLECTVLM_ORCH_EPISODE_WORKERS": "0"})
    if not redis_answers(REDIS_URL):
        pytest.skip(f"no Redis answers at {REDIS_URL}")
    expected = r"(?s)orchestrator exited with code [1-9].*REFLECTVLM_ORCH_EPISODE_WORKERS: got .0."
    with pytest.raises(StackError, match=expected):
        stack.start()
    assert stack.processes and all(p.process.poll() is not None for p in stack.processes)

    # a child that dies later: check() names it; leaving the block stops the rest
    with Stack(sim_workers=2, port_base=0, redis_url=REDIS_URL, vlm=False, orchestrator=False,
               log_dir=tmp_path / "logs2") as stack:
        victim = stack.processes[0]
        victim.process.kill()
        victim.process.wait()
        with pytest.raises(StackError, match=re.escape(f"sim-worker ({victim.url}) exited")):
            stack.check()
    assert all(p.process.poll() is not None for p in stack.processes)


def test_a_taken_port_is_refused_before_anything_starts(tmp_path) -> None:
    import socket

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        base = busy.getsockname()[1] - 1  # the first sim worker would take base + 1
        stack = Stack(sim_workers=1, port_base=base, redis_url=REDIS_URL, vlm=False, orchestrator=False,
                      log_dir=tmp_path)
        with pytest.raises(StackError, match=f"port {base + 1} .*in use"):
            stack.start()
    assert stack.processes == []


@pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")
def test_cli_up_prints_the_table_and_stops_all_on_sigterm(tmp_path) -> None:
    env = dict(os.environ, REFLECTVLM_ORCH_REDIS_URL=REDIS_URL, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", "up", "--port-base", "0", "--no-vlm", "--log-dir",
         str(tmp_path / "logs")],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )
    lines: list[str] = []
    try:
        deadline = time.monotonic() + 60
        while not any("Ctrl-C stops everything" in line for line in lines):
            line = proc.stdout.readline()
            assert line or proc.poll() is None, "".join(lines)
            lines.append(line)
            assert time.monotonic() < deadline, "".join(lines)
        text = "".join(lines)
        rows = {m.group(1): (m.group(2), int(m.group(3)))
                for m in re.finditer(r"^(sim-worker|orchestrator)\s+(http://\S+)\s+(\d+)", text, re.M)}
        assert set(rows) == {"sim-worker", "orchestrator"}, text
        assert httpx.get(f"{rows['orchestrator'][0]}/readyz", timeout=5).status_code == 200
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    assert "stopped." in out
    for _, pid in rows.values():
        deadline = time.monotonic() + 5
        while not gone(pid) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert gone(pid), f"child {pid} still runs"


@pytest.mark.skipif(not redis_answers(REDIS_URL), reason=f"no Redis answers at {REDIS_URL}")
def test_stack_dagger_workers_pull_jobs_from_its_redis_and_step_on_its_sim_workers(tmp_path) -> None:
    from orchestrator.dagger.jobs import JobQueue, RolloutJob
    from orchestrator.dagger.rollouts import is_complete, job_path
    from orchestrator.settings import WorkerSettings
    from tests.orchestrator.dagger_helpers import REDIS_DB_URL, cleanup_redis, tiny_checkpoint

    tok = f"t{uuid.uuid4().hex[:8]}"
    queue_env = {"REFLECTVLM_WORKER_QUEUE": f"dagger-{tok}", "REFLECTVLM_WORKER_TORCH_THREADS": "1"}
    job = RolloutJob(run=f"run-{tok}", iteration=1, task_seed=3, init_seed=0,
                     checkpoint=str(tiny_checkpoint(tmp_path / "ckpt")), out_dir=str(tmp_path / "rollouts"), p=0.0,
                     horizon=2, max_steps=3, image_size=64)
    try:
        with Stack(sim_workers=1, port_base=0, redis_url=REDIS_DB_URL, vlm=False, orchestrator=False,
                   dagger_workers=1, log_dir=tmp_path / "logs", env=queue_env) as stack:
            assert [e.name for e in stack.entries] == ["redis", "sim-worker", "dagger-worker"]
            queue = JobQueue(WorkerSettings(redis_url=REDIS_DB_URL, queue=f"dagger-{tok}"))
            queue.enqueue([job])
            deadline = time.monotonic() + 90
            while queue.status(job.job_id).status != "finished":
                assert time.monotonic() < deadline, (tmp_path / "logs" / "dagger-worker-0.log").read_text()[-2000:]
                stack.check()
                time.sleep(0.2)
            assert is_complete(job_path(job))
            log = (tmp_path / "logs" / "dagger-worker-0.log").read_text()
            assert f"queue dagger-{tok}" in log and f"sim {stack.urls['sim_workers'][0]}" in log, log[-2000:]
            assert f"queue dagger-{tok}" in stack.table()  # the queue the worker was given
            worker = stack.processes[-1]
        assert worker.process.poll() is not None
    finally:
        cleanup_redis(tok)
