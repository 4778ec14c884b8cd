"""The rollout queue and its workers, against the real Redis and real worker processes:
at-least-once delivery with one copy of the samples, JSON on the wire, Redis outages."""

from __future__ import annotations

import json
import shutil
import threading
import time
import zlib

import pytest
import redis

from orchestrator.dagger.jobs import JobQueue, QueueUnavailable, RolloutJob
from orchestrator.dagger.rollouts import (
    STAGING_PREFIX,
    aggregate,
    complete_jobs,
    execute_rollout,
    is_complete,
    job_path,
    learner_agreement,
)
from tests.helpers import free_port
from tests.orchestrator.dagger_helpers import (
    REDIS_DB_URL,
    RedisServer,
    WorkerProcess,
    needs_redis,
    settings_for,
    wait_until,
)


def make_job(tok, out_dir, checkpoint, task=3, init=0, p=0.0, max_steps=4, iteration=1) -> RolloutJob:
    return RolloutJob(run=f"run-{tok}", iteration=iteration, task_seed=task, init_seed=init,
                      checkpoint=str(checkpoint), out_dir=str(out_dir), p=p, horizon=2, max_steps=max_steps,
                      image_size=64)


def test_rollout_job_payload_round_trips_and_rejects_unknown_fields(tmp_path, checkpoint):
    job = make_job("x", tmp_path, checkpoint)
    assert RolloutJob.from_json(json.loads(json.dumps(job.to_json()))) == job
    assert job.key == ("run-x", 1, 3, 0) and job.job_id == "dagger-run-x-i1-t3-s0"
    with pytest.raises(ValueError, match="unknown rollout job field.*'colour'"):
        RolloutJob.from_json({**job.to_json(), "colour": "red"})
    with pytest.raises(ValueError, match="p must be in"):
        RolloutJob(**{**job.to_json(), "p": 1.5})


@needs_redis
def test_enqueue_is_idempotent_json_on_the_wire_and_status_is_queryable(tmp_path, checkpoint, tok):
    queue = JobQueue(settings_for(tok))
    jobs = [make_job(tok, tmp_path, checkpoint, task=t) for t in (3, 5)]
    first = queue.enqueue(jobs)
    again = queue.enqueue(jobs)
    assert sorted(first.new) == sorted(j.job_id for j in jobs) and not first.existing
    assert sorted(again.existing) == sorted(j.job_id for j in jobs) and not again.new
    assert queue.counts()["queued"] == 2
    state = queue.status(jobs[0].job_id)
    assert state.status == "queued" and state.retries_left == 3
    raw = redis.Redis.from_url(REDIS_DB_URL).hget(f"rq:job:{jobs[0].job_id}", "data")
    payload = json.loads(zlib.decompress(raw))  # RQ compresses it; inside: JSON, not pickle
    assert payload[0] == "orchestrator.dagger.worker.perform_rollout" and payload[2][0]["task_seed"] == 3
    assert queue.status("dagger-nothing-here").status == "missing"


def test_a_job_delivered_twice_at_once_leaves_one_copy(tmp_path, checkpoint):
    """Two deliveries of one job run side by side to the end; the first rename wins,
    the other discards its copy; a third delivery finds the job complete at once."""
    from services.sim_worker.simulator import Simulator
    from services.vlm_server.service import LocalPolicy

    sim, policy = Simulator(cache_size=2), LocalPolicy.load(checkpoint)
    job = make_job("twice", tmp_path / "rollouts", checkpoint, p=0.5, max_steps=3)
    both_staged = threading.Barrier(2, timeout=60)
    outcomes = []

    def deliver():
        outcomes.append(execute_rollout(job, sim, policy, before_publish=lambda _staging: both_staged.wait()))

    threads = [threading.Thread(target=deliver) for _ in range(2)]
    try:
        for t in threads:
            t.start()
        for t in threads:
            t.join(120)
        third = execute_rollout(job, sim, policy)
    finally:
        sim.close()
    assert sorted(o.status for o in outcomes) == ["duplicate", "published"]
    assert third.status == "duplicate" and third.samples == outcomes[0].samples
    rollouts = tmp_path / "rollouts"
    assert list(complete_jobs(rollouts)) == [job.dir_name]
    assert not list(rollouts.glob(f"{STAGING_PREFIX}*"))  # the loser removed its copy
    manifest = aggregate(rollouts, [job.dir_name], tmp_path / "dataset")
    assert manifest["episodes"] == 1 and manifest["examples"]["total"] == 2 * manifest["steps"]
    assert manifest["learner"]["steps"] == manifest["steps"]  # p 0.5 asks the learner at every step
    episode = json.loads(next((complete_jobs(rollouts)[job.dir_name] / "episodes").glob("*.json")).read_text())
    assert set(episode["steps"][0]["piece_facts"]) == set(episode["colors"])  # perception labels, as collect's
    only_propose = aggregate(rollouts, [job.dir_name], tmp_path / "propose-only", kinds=("propose",))
    assert only_propose["examples"] == {"propose": manifest["steps"], "reflect": 0, "total": manifest["steps"]}


@needs_redis
def test_a_worker_killed_mid_job_has_its_job_redelivered_and_the_samples_kept_once(tmp_path, checkpoint, tok):
    """A real worker process is SIGKILLed while its job runs (slow steps); the job's
    heartbeat expires, RQ's abandoned-job handling puts it back (one retry spent), a
    second worker completes it, and the dataset holds each sample exactly once."""
    settings = settings_for(tok, step_delay_s=0.6)
    queue = JobQueue(settings)
    rollouts = tmp_path / "rollouts"
    job = make_job(tok, rollouts, checkpoint, p=0.0, max_steps=6)
    queue.enqueue([job])
    first = WorkerProcess(settings, f"{tok}-a", tmp_path / "worker-a.log")
    second = None
    try:
        staged = wait_until(lambda: [p for p in rollouts.glob(f"{STAGING_PREFIX}*") if (p / "frames").exists()
                                     and any((p / "frames").glob("*/001.png"))], 90, "the first worker to be mid-job")
        assert queue.status(job.job_id).status == "started"
        first.kill()
        assert not is_complete(job_path(job))
        second = WorkerProcess(settings, f"{tok}-b", tmp_path / "worker-b.log")
        wait_until(lambda: is_complete(job_path(job)), 120, "the redelivered job to complete")
        state = wait_until(lambda: (s := queue.status(job.job_id)).status == "finished" and s, 30, "finished status")
    finally:
        first.kill()
        if second is not None:
            assert second.stop() == 0
    assert state.retries_left == settings.job_retries - 1  # the abandoned attempt counted as a retry
    assert state.result["status"] == "published"
    assert f"{tok}-b" in (state.worker or "")
    assert list(complete_jobs(rollouts)) == [job.dir_name]
    assert staged[0].exists()  # the killed delivery's staging copy is left, and never read
    manifest = aggregate(rollouts, [job.dir_name], tmp_path / "dataset")
    examples = json.loads((tmp_path / "dataset" / "llava.json").read_text())
    assert manifest["episodes"] == 1 and manifest["steps"] >= 2
    assert len(examples) == 2 * manifest["steps"] and len({e["id"] for e in examples}) == len(examples)


def test_enqueue_with_redis_down_is_a_clear_error(tmp_path, checkpoint):
    port = free_port()
    queue = JobQueue(settings_for("down", redis_url=f"redis://127.0.0.1:{port}/0", redis_timeout_s=0.5))
    with pytest.raises(QueueUnavailable, match=rf"cannot reach Redis at redis://127.0.0.1:{port}/0 .*redis-server"):
        queue.enqueue([make_job("down", tmp_path, checkpoint)])
    with pytest.raises(QueueUnavailable, match="cannot reach Redis"):
        queue.status("anything")


def test_a_worker_without_redis_retries_with_backoff_and_gives_up_cleanly(tmp_path):
    port = free_port()
    settings = settings_for("nored", redis_url=f"redis://127.0.0.1:{port}/0", redis_give_up_s=2.5,
                            reconnect_max_s=1.0)
    worker = WorkerProcess(settings, "nored", tmp_path / "worker.log")
    try:
        worker.proc.wait(60)
    finally:
        worker.stop()
    log = worker.text()
    assert worker.proc.returncode == 3, log
    assert f"Redis at redis://127.0.0.1:{port}/0 unreachable" in log and "retrying in 0.5 s" in log
    assert "retrying in 1.0 s" in log and "giving up" in log
    assert "Traceback" not in log


@pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs redis-server to start a private Redis")
def test_a_worker_survives_redis_going_away_and_coming_back(tmp_path, checkpoint):
    """A private redis-server dies (SIGKILL, no persistence) while the worker runs a
    job: the job's samples are written anyway, the worker says it waits for Redis,
    and when Redis is back (empty) it takes new jobs; samples written before are kept."""
    server = RedisServer(free_port(), tmp_path / "redis.log")
    server.start()
    settings = settings_for("bounce", redis_url=server.url, step_delay_s=0.5, reconnect_max_s=1.0)
    rollouts = tmp_path / "rollouts"
    one, two, three = (make_job("bounce", rollouts, checkpoint, task=t, p=0.0, max_steps=5) for t in (3, 5, 6))
    worker = WorkerProcess(settings, "bounce", tmp_path / "worker.log")
    try:
        JobQueue(settings).enqueue([one, two])
        wait_until(lambda: is_complete(job_path(one)), 90, "job one")
        before = (job_path(one) / "llava.json").read_bytes()
        wait_until(lambda: any(p for p in rollouts.glob(f"{STAGING_PREFIX}*")), 30, "job two to start")
        server.kill()
        wait_until(lambda: is_complete(job_path(two)), 60, "job two to finish while Redis is down")
        wait_until(lambda: "unreachable" in worker.text(), 20, "the worker to say it lost Redis")
        time.sleep(1.5)
        assert worker.alive, worker.text()
        server.start()
        queue = JobQueue(settings)
        queue.enqueue([three])  # Redis came back empty; the loop would enqueue what is not on disk
        wait_until(lambda: is_complete(job_path(three)), 90, "job three after Redis came back")
        assert worker.alive
    finally:
        code = worker.stop()
        server.kill()
    log = worker.text()
    assert code == 0, log
    assert (job_path(one) / "llava.json").read_bytes() == before
    assert sorted(complete_jobs(rollouts)) == sorted(j.dir_name for j in (one, two, three))
    assert "answers again" in log and "Traceback" not in log, log


def test_a_worker_sends_its_service_token_to_the_sim_workers(monkeypatch):
    from orchestrator.clients import ServiceError
    from orchestrator.dagger.worker import RolloutContext
    from orchestrator.settings import WorkerSettings
    from services.common.schemas import TaskSpec
    from services.common.settings import SimWorkerSettings, load_settings
    from services.sim_worker.app import create_sim_app
    from tests.helpers import serve_app, wait_for_http

    with serve_app(create_sim_app(SimWorkerSettings(port=0, auth_token="s3cret"))) as url:
        wait_for_http(f"{url}/healthz", timeout=60)
        monkeypatch.setenv("REFLECTVLM_WORKER_SIM_URLS", url)
        monkeypatch.setenv("REFLECTVLM_WORKER_SERVICE_RETRIES", "0")
        without = RolloutContext(load_settings(WorkerSettings))
        with pytest.raises(ServiceError, match="401"):
            without.sim().describe(TaskSpec(seed=3))
        without.close()
        monkeypatch.setenv("REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN", "s3cret")
        with_token = RolloutContext(load_settings(WorkerSettings))
        assert with_token.sim().describe(TaskSpec(seed=3)).colors
        with_token.close()


@needs_redis
def test_queue_collector_reports_jobs_by_state_and_whether_redis_answers(tmp_path, checkpoint, tok):
    from prometheus_client import CollectorRegistry

    from orchestrator.dagger.jobs import QueueCollector

    registry = CollectorRegistry()
    registry.register(QueueCollector(settings_for(tok)))
    JobQueue(settings_for(tok)).enqueue([make_job(tok, tmp_path, checkpoint, task=t) for t in (3, 5)])
    assert registry.get_sample_value("reflectvlm_dagger_queue_up") == 1
    assert registry.get_sample_value("reflectvlm_dagger_jobs", {"state": "queued"}) == 2
    assert registry.get_sample_value("reflectvlm_dagger_jobs", {"state": "failed"}) == 0
    down = CollectorRegistry()
    down.register(QueueCollector(settings_for(tok, redis_url=f"redis://127.0.0.1:{free_port()}/0")))
    assert down.get_sample_value("reflectvlm_dagger_queue_up") == 0
    assert down.get_sample_value("reflectvlm_dagger_jobs", {"state": "queued"}) is None


def test_learner_agreement_counts_the_learners_answers_by_the_experts_verb():
    """Steps without a learner answer (p 0) are not counted; an episode that ran to its
    limit without success is a loop, one that succeeded on its last step is not."""
    def step(expert, learner, acceptable=None):
        return {"expert_action": expert, "learner_action": learner, "acceptable": acceptable or [expert]}

    looping = {"success": False, "num_steps": 3, "max_steps": 3, "steps": [
        step("pick up red", "pick up red"), step("put down red", "insert red"), step("put down red", "insert red")]}
    finished = {"success": True, "num_steps": 2, "max_steps": 2, "steps": [
        step("pick up blue", "pick up green", ["pick up blue", "pick up green"]), step("insert blue", None)]}
    summary = learner_agreement([looping, finished])
    assert summary["steps"] == 4 and summary["accuracy"] == 0.5
    assert summary["by_expert_verb"] == {"pick up": {"steps": 2, "accuracy": 1.0},
                                         "put down": {"steps": 2, "accuracy": 0.0}}
    assert summary["episodes_at_step_limit"] == 1
    assert learner_agreement([]) == {"steps": 0, "accuracy": None, "by_expert_verb": {}, "episodes_at_step_limit": 0}
