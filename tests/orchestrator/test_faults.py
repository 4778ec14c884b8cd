"""Faults of the orchestrator API (issue 20, defect 1): every episode and evaluation
record reaches a final state after a Redis outage or a crash of its replica, and an
evaluation a crash cut short resumes with nothing lost or doubled. A private
redis-server (stopped, restarted on the same port, its data kept), real uvicorn, the
orchestrator as a real process killed with -9."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import httpx  # noqa: E402
import pytest  # noqa: E402
import redis  # noqa: E402

from orchestrator.api import create_orchestrator_app  # noqa: E402
from orchestrator.processes import ServiceProcess, spawn_service, wait_ready  # noqa: E402
from orchestrator.settings import OrchestratorSettings  # noqa: E402
from orchestrator.store import EpisodeStore  # noqa: E402
from orchestrator.up import redis_answers  # noqa: E402
from services.common.settings import SimWorkerSettings  # noqa: E402
from services.sim_worker.app import create_sim_app  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402
from tests.helpers import free_port, serve_app, wait_for_http  # noqa: E402
from tests.orchestrator.scripted import ScriptedPolicy, SlowSim  # noqa: E402

pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None, reason="redis-server is not installed")

FINAL = {"completed", "failed", "interrupted"}
# random seed 43 on task 3: 30 steps, no "done", unsolved
LONG_RANDOM = {"task": {"seed": 3}, "init_seed": 0, "mode": "random", "seed": 43, "max_steps": 30}


class PrivateRedis:
    """A redis-server of the test's own on a fixed port; ``stop`` saves its data
    (``SHUTDOWN SAVE``) and ``start`` loads it again, as a restarted Redis would."""

    def __init__(self, directory: Path, port: int | None = None) -> None:
        self.dir = directory
        self.dir.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen | None = None

    def start(self) -> None:
        cmd = [shutil.which("redis-server"), "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
               "--appendonly", "no", "--dir", str(self.dir), "--dbfilename", "dump.rdb"]
        with open(self.dir / "redis.log", "ab") as log:
            self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 10
        while not redis_answers(self.url, timeout=0.5):
            assert self.proc.poll() is None and time.monotonic() < deadline, (self.dir / "redis.log").read_text()
            time.sleep(0.05)

    def stop(self) -> None:
        client = redis.Redis.from_url(self.url)
        try:
            client.shutdown(save=True)
        except redis.ConnectionError:  # the server closes the connection as it exits
            pass
        self.proc.wait(10)

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)


@pytest.fixture
def private_redis(tmp_path):
    server = PrivateRedis(tmp_path / "redis")
    server.start()
    yield server
    server.kill()


@pytest.fixture(scope="module")
def slow_sim_url():
    """A sim worker (real uvicorn, in this process) whose steps take 0.1 s longer."""
    sim = Simulator()
    with serve_app(create_sim_app(SimWorkerSettings(port=0), simulator=SlowSim(sim, 0.1))) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        yield url


def orchestrator_env(redis_url: str, prefix: str, runs: Path, sim_url: str, **extra: str) -> dict[str, str]:
    env = {"REFLECTVLM_ORCH_REDIS_URL": redis_url, "REFLECTVLM_ORCH_REDIS_PREFIX": prefix,
           "REFLECTVLM_ORCH_RUNS_DIR": str(runs), "REFLECTVLM_ORCH_SIM_URLS": sim_url,
           "REFLECTVLM_ORCH_SERVICE_RETRIES": "0", "REFLECTVLM_ORCH_LOG_LEVEL": "warning",
           "REFLECTVLM_ORCH_AUTH_TOKEN": "", "REFLECTVLM_ORCH_SERVICE_AUTH_TOKEN": "", "MUJOCO_GL": "egl"}
    env.update(extra)
    return env


def start_orchestrator(env: dict[str, str], log_dir: Path) -> ServiceProcess:
    """``reflectvlm serve orchestrator`` as a child process, ready."""
    proc = spawn_service("orchestrator", log_dir=log_dir, extra_env=env)
    try:
        wait_ready([proc], timeout=60)
    except BaseException:
        proc.process.kill()
        raise
    return proc


def wait_for(predicate, timeout: float, what: str, every: float = 0.1):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        assert time.monotonic() < deadline, f"timed out after {timeout:.0f} s waiting for {what}"
        time.sleep(every)


def result_lines(run_dir: Path) -> list[dict]:
    path = run_dir / "results.jsonl"
    return [json.loads(line) for line in path.read_text().splitlines()] if path.exists() else []


def test_a_redis_outage_during_episodes_leaves_every_record_final(live_server, private_redis, tmp_path) -> None:
    """Redis stops for 10 s while 4 propose episodes run: each record ends completed,
    or failed with the reason, within 30 s of Redis answering again."""
    prefix = f"reflectvlm-faults-{uuid.uuid4().hex[:8]}"
    settings = OrchestratorSettings(port=0, redis_url=private_redis.url, redis_prefix=prefix,
                                    runs_dir=str(tmp_path / "runs"), episode_workers=2, service_retries=0,
                                    redis_timeout_s=0.5)
    policy = ScriptedPolicy(lambda req: f"pick up {req.colors[0]}")  # never solves: every episode runs max_steps
    app = create_orchestrator_app(settings, sim=SlowSim(Simulator(), 0.1), policy=policy)
    base = live_server(app)
    store = EpisodeStore(private_redis.url, prefix=prefix, timeout_s=0.5)
    ids = []
    for _ in range(4):
        resp = httpx.post(f"{base}/v1/episodes", json={"task": {"seed": 3}, "init_seed": 0, "mode": "propose",
                                                       "max_steps": 25}, timeout=10)
        assert resp.status_code == 202, resp.text
        ids.append(resp.json()["episode_id"])
    wait_for(lambda: len(store.get_episode(ids[0])["steps"]) >= 2, 30, "the first episode's second step")

    private_redis.stop()
    time.sleep(10)
    private_redis.start()
    back = time.monotonic()

    def records() -> list[dict]:
        return [store.get_episode(i) for i in ids]

    try:
        wait_for(lambda: all(r is not None and r["status"] in FINAL for r in records()), 30,
                 "every episode record to be final")
    finally:
        print({i: (r or {}).get("status") for i, r in zip(ids, records(), strict=True)})
    assert time.monotonic() - back < 30
    final = records()
    failed = [r for r in final if r["status"] == "failed"]
    assert failed, [r["status"] for r in final]  # the outage cut the episodes that were running
    for record in failed:
        assert "Redis at" in record["reason"] and "unavailable" in record["reason"], record["reason"]
        assert record["finished_at"] is not None
    assert all(r["status"] in {"completed", "failed"} for r in final), [r["status"] for r in final]
    assert not store.running_records(), "the index of running records still lists some"
    store.close()


def test_a_killed_replica_s_records_are_marked_interrupted_and_its_evaluation_resumes(
        private_redis, slow_sim_url, tmp_path) -> None:
    """The orchestrator process is killed with -9 mid-evaluation (and mid-episode); a
    new one marks the dead replica's records interrupted; the evaluation resumes and
    ends with each of its episodes exactly once in results.jsonl."""
    prefix = f"reflectvlm-faults-{uuid.uuid4().hex[:8]}"
    env = orchestrator_env(private_redis.url, prefix, tmp_path / "runs", slow_sim_url,
                           REFLECTVLM_ORCH_REPLICA_LEASE_S="2")
    store = EpisodeStore(private_redis.url, prefix=prefix)
    first = start_orchestrator(env, tmp_path / "logs")
    second = None
    try:
        resp = httpx.post(f"{first.url}/v1/evaluations", json={"modes": ["random"], "tasks": "eval100", "limit": 6,
                                                               "max_steps": 8, "concurrency": 1}, timeout=10)
        assert resp.status_code == 202, resp.text
        evaluation_id, run_dir = resp.json()["evaluation_id"], Path(resp.json()["run_dir"])
        resp = httpx.post(f"{first.url}/v1/episodes", json=LONG_RANDOM, timeout=10)
        assert resp.status_code == 202, resp.text
        episode_id = resp.json()["episode_id"]
        wait_for(lambda: len(result_lines(run_dir)) >= 2, 60, "two finished evaluation episodes")
        wait_for(lambda: store.get_episode(episode_id)["steps"], 30, "the episode's first step")

        first.process.kill()  # -9: no shutdown code runs
        first.process.wait(10)
        assert store.get_evaluation(evaluation_id)["status"] == "running"
        assert store.get_episode(episode_id)["status"] == "running"
        finished_before = len(result_lines(run_dir))

        second = start_orchestrator(env, tmp_path / "logs")
        evaluation = wait_for(lambda: (doc := store.get_evaluation(evaluation_id))["status"] != "running" and doc,
                              15, "the dead replica's evaluation to be marked")
        episode = wait_for(lambda: (doc := store.get_episode(episode_id))["status"] != "running" and doc,
                           15, "the dead replica's episode to be marked")
        assert evaluation["status"] == "interrupted" and "lease" in evaluation["reason"], evaluation
        assert episode["status"] == "interrupted" and episode["finished_at"] is not None, episode
        assert 1 <= episode["num_steps"] < 30

        resp = httpx.post(f"{second.url}/v1/evaluations/{evaluation_id}/resume", timeout=10)
        assert resp.status_code == 202, resp.text
        assert resp.json()["run_dir"] == str(run_dir)
        done = wait_for(lambda: (doc := store.get_evaluation(evaluation_id))["status"] != "running" and doc,
                        90, "the resumed evaluation")
        assert done["status"] == "completed", done
        assert done["resumes"] == 1 and done["summary"]["episodes_run_now"] == 6 - finished_before

        rows = result_lines(run_dir)
        keys = [(r["task"]["seed"], r["init_seed"]) for r in rows]
        assert len(rows) == 6 and len(set(keys)) == 6, keys  # nothing lost, nothing doubled
        assert all(r["status"] == "completed" for r in rows)
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["modes"]["random"]["completed"] == 6 and summary["modes"]["random"]["failed"] == 0

        again = httpx.post(f"{second.url}/v1/evaluations/{evaluation_id}/resume", timeout=10)
        assert again.status_code == 409 and "completed" in again.json()["error"], again.text
        missing = httpx.post(f"{second.url}/v1/evaluations/nope/resume", timeout=10)
        assert missing.status_code == 404
    finally:
        for proc in (first, second):
            if proc is not None:
                proc.stop(timeout=15)
        store.clear()
        store.close()


def test_a_final_state_redis_refused_past_the_retry_window_is_written_once_it_answers(private_redis) -> None:
    """Redis is away longer than final_write_retry_s: the end is kept in memory and the
    heartbeat writes it when Redis is back (the record does not stay running)."""
    from orchestrator.api import FinalWrites, Heartbeat

    store = EpisodeStore(private_redis.url, prefix=f"reflectvlm-faults-{uuid.uuid4().hex[:8]}", timeout_s=0.5)
    running = {"episode_id": "e1", "status": "running", "replica": "r1", "steps": []}
    store.save_episode("e1", running)
    finals = FinalWrites(store, retry_s=0.5)
    heartbeat = Heartbeat(store, "r1", lease_s=30, finals=finals)
    heartbeat.beat()
    private_redis.stop()
    started = time.monotonic()
    assert finals.write("episode", "e1", {**running, "status": "failed", "reason": "boom"}) is False
    assert 0.4 < time.monotonic() - started < 5  # retried for the window, then kept
    heartbeat.beat()  # Redis still away: nothing raised, still kept
    assert finals.flush() == 1
    private_redis.start()
    heartbeat.beat()
    assert finals.flush() == 0
    assert store.get_episode("e1")["status"] == "failed" and not store.running_records()
    store.clear()
    store.close()
