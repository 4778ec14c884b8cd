"""The DAgger loop end to end (real Redis, a real worker process, the real simulator,
a tiny VLM): checkpoint, record, evaluation and table; a crash between phases
resumes without enqueueing again; the variant table; the CLI's Redis-down error."""

from __future__ import annotations

import dataclasses
import json
import re
import subprocess
import sys
import time
from pathlib import Path

import pytest

from orchestrator.dagger.config import DaggerConfig
from orchestrator.dagger.jobs import JobQueue
from orchestrator.dagger.loop import DaggerHooks, DaggerInterrupted, run_dagger, sample_jobs
from orchestrator.dagger.report import refused_percent, variant_name, variant_table
from orchestrator.dagger.state import PHASES, DaggerError, DaggerState
from tests.helpers import free_port
from tests.orchestrator.dagger_helpers import (
    REDIS_DB_URL,
    REPO,
    expert_rollout,
    needs_redis,
    settings_for,
)


def small_config(out_dir, checkpoint, **overrides) -> DaggerConfig:
    options = dict(out_dir=str(out_dir), iterations=1, trajectories=2, workers=1, p=0.5, horizon=2,
                   init=str(checkpoint), tasks="seeds:3-8", init_seeds=2, max_steps=3, image_size=64, epochs=1.0,
                   batch_size=4, lr=1e-3, eval_examples=4, eval_tasks=1, eval_max_steps=2, poll_s=0.2,
                   rollout_timeout_s=240)
    options.update(overrides)
    return DaggerConfig(**options)


def test_jobs_are_distinct_training_boards_and_the_same_every_time(tmp_path, checkpoint):
    config = small_config(tmp_path / "run", checkpoint, trajectories=4)
    jobs = sample_jobs(config, 1, checkpoint, "v")
    assert len({(j.task_seed, j.init_seed) for j in jobs}) == 4 and all(3 <= j.task_seed <= 8 for j in jobs)
    assert sample_jobs(config, 1, checkpoint, "v") == jobs
    assert sample_jobs(config, 2, checkpoint, "v") != jobs
    with pytest.raises(ValueError, match="held out"):
        small_config(tmp_path / "x", checkpoint, tasks="seeds:890-910")


@needs_redis
def test_the_loop_trains_evaluates_and_resumes_after_a_crash_without_enqueueing_again(tmp_path, checkpoint, tok,
                                                                                     monkeypatch, dynamics_checkpoint):
    settings = settings_for(tok, heartbeat_ttl_s=5)
    config = small_config(tmp_path / "runs" / f"loop-{tok}", checkpoint,
                          eval_modes=("propose", "reflect-sim", "reflect-diffusion"),
                          dynamics_checkpoint=str(dynamics_checkpoint), tower_lr=2e-4, report_to=("tensorboard",))

    def crash(iteration, phase):
        if phase == "enqueue":
            raise DaggerInterrupted("simulated crash after the enqueue phase")

    with pytest.raises(DaggerInterrupted):
        run_dagger(config, settings, hooks=DaggerHooks(after_phase=crash), progress=False)
    state = json.loads((tmp_path / "runs" / f"loop-{tok}" / "state.json").read_text())
    assert list(state["iterations"]["1"]["phases"]) == ["enqueue"] and state["status"] == "failed"
    queue = JobQueue(settings)
    job_ids = [f"dagger-{config.run_key.replace('.', '_')}-i1-t{j['task_seed']}-s{j['init_seed']}"
               for j in state["iterations"]["1"]["phases"]["enqueue"]["jobs"]]
    before = {i: queue.status(i) for i in job_ids}
    assert all(s.status == "queued" for s in before.values())

    enqueued = []
    original = JobQueue.enqueue
    monkeypatch.setattr(JobQueue, "enqueue", lambda self, jobs, replace=(): enqueued.extend(jobs) or original(
        self, jobs, replace))
    started = time.monotonic()
    summary = run_dagger(config, settings, progress=False)
    took = time.monotonic() - started
    assert enqueued == []  # resumed at the rollouts phase: nothing enqueued again
    after = {i: queue.status(i) for i in job_ids}
    assert all(after[i].enqueued_at == before[i].enqueued_at for i in job_ids)
    assert all(after[i].status == "finished" for i in job_ids)

    run = tmp_path / "runs" / f"loop-{tok}"
    state = DaggerState(run / "state.json", json.loads((run / "state.json").read_text()))
    assert state.data["status"] == "completed" and list(state.iteration(1)["phases"]) == list(PHASES)
    record = json.loads((run / "iter_1" / "checkpoint" / "training_record.json").read_text())
    assert record["config"]["tower_lr"] == 2e-4 and "--tower-lr 0.0002" in config.command()
    assert record["data"]["kinds"] == {"propose": record["data"]["train_examples"] // 2,
                                       "reflect": record["data"]["train_examples"] // 2}
    from services.vlm_server.model import VLMPolicy

    assert VLMPolicy.load(run / "iter_1" / "checkpoint").model_version.startswith("checkpoint@")
    from orchestrator.training_curves import find_metrics
    from services.common.training_log import read_metrics

    (label, metrics), = find_metrics(run)  # the iteration's curves, in its checkpoint directory
    steps = [r["step"] for r in read_metrics(metrics) if "loss" in r]
    assert label == "iter 1" and steps == list(range(1, record["steps"] + 1))
    assert list((run / "iter_1" / "checkpoint" / "tensorboard").glob("events.out.tfevents.*"))
    evaluation = json.loads((run / "iter_1" / "eval" / "summary.json").read_text())
    assert set(evaluation["modes"]) == {"propose", "reflect-sim", "reflect-diffusion"}
    assert all(m["failed"] == 0 for m in evaluation["modes"].values()), evaluation["modes"]
    assert evaluation["modes"]["reflect-diffusion"]["model_versions"]  # imagined by the dynamics checkpoint
    iteration = json.loads((run / "iter_1" / "summary.json").read_text())
    assert set(iteration["variants"]) == {"w/o reflect@test", "reflect w/ sim", "reflect w/ diffusion"}
    assert iteration["rollouts"]["complete"] == 2 and iteration["dataset"]["episodes"] == 2
    table = (run / "table.md").read_text()
    assert "| variant | iter 1 |" in table and "| w/o reflect@test |" in table and "| reflect w/ sim |" in table
    assert "| reflect w/ diffusion |" in table
    assert f"--dynamics-checkpoint {dynamics_checkpoint}" in config.command()
    assert summary["table"] == table.strip()
    assert (run / "iter_1" / "rollouts").is_dir() and not list((run / "iter_1" / "rollouts").glob(".staging-*"))

    again = time.monotonic()
    assert run_dagger(config, settings, progress=False)["table"] == summary["table"]  # all phases done: skipped
    assert time.monotonic() - again < took / 2
    with pytest.raises(DaggerError, match="other settings.*changed: p"):
        run_dagger(dataclasses.replace(config, p=0.3), settings, progress=False)


def test_variant_names_and_a_table_from_two_runs():
    assert variant_name(False, "propose") == "w/o reflect"
    assert variant_name(True, "propose") == "w/o reflect@test"
    assert variant_name(True, "reflect-sim") == "reflect w/ sim"

    def iteration(run, k, reflect, rates):
        return {"run": run, "iteration": k, "variants": {
            variant_name(reflect, mode): {"success_rate": rate, "success_std": 1.5, "seeds": seeds}
            for mode, (rate, seeds) in rates.items()}}

    table = variant_table([
        iteration("with", 1, True, {"propose": (64.4, 1), "reflect-sim": (66.8, 1)}),
        iteration("with", 2, True, {"propose": (76.0, 1), "reflect-sim": (75.4, 1)}),
        iteration("without", 1, False, {"propose": (58.2, 5)}),
    ])
    lines = table.splitlines()
    assert lines[0] == "| variant | iter 1 | iter 2 |"
    assert lines[2] == "| w/o reflect | 58.2 ± 1.5 | - |"
    assert lines[3] == "| w/o reflect@test | 64.4 | 76.0 |"
    assert lines[4] == "| reflect w/ sim | 66.8 | 75.4 |"
    # the paper's row under each of its variants, in the same columns; once when two runs share a variant
    with_paper = variant_table([
        iteration("with", 0, True, {"propose": (48.3, 3)}),
        iteration("with", 3, True, {"propose": (70.0, 3), "reflect-sim": (71.0, 3)}),
        iteration("again", 3, True, {"propose": (69.0, 3)}),
    ], paper=True).splitlines()
    assert with_paper[2:] == ["| w/o reflect@test (again) | - | 69.0 ± 1.5 |",
                              "| paper: w/o reflect@test | 47.8 | 82.2 |",
                              "| w/o reflect@test (with) | 48.3 ± 1.5 | 70.0 ± 1.5 |",
                              "| reflect w/ sim | - | 71.0 ± 1.5 |",
                              "| paper: reflect w/ sim | - | 85.4 |"]
    with pytest.raises(ValueError, match="the paper's rows are success %"):
        variant_table([iteration("with", 1, True, {"propose": (64.4, 1)})], metric="refused", paper=True)


def test_cli_dagger_with_redis_down_says_so_and_exits_2(tmp_path, checkpoint):
    port = free_port()
    env = {"REFLECTVLM_WORKER_REDIS_TIMEOUT_S": "0.5", "PATH": "/usr/bin:/bin", "MUJOCO_GL": "egl"}
    done = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", "dagger", "--out", str(tmp_path / "run"), "--init", str(checkpoint),
         "--trajectories", "1", "--workers", "0", "--redis-url", f"redis://127.0.0.1:{port}/0", "--quiet"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2, done.stderr
    assert f"cannot reach Redis at redis://127.0.0.1:{port}/0" in done.stderr
    assert "rerun the same command" in done.stderr and "Traceback" not in done.stderr


def test_reload_vlm_serves_the_new_checkpoint_and_a_worker_refuses_another_version(tmp_path, checkpoint):
    import shutil

    from orchestrator.clients import HttpPolicyClient, ServiceError, reload_vlm, served_version
    from orchestrator.dagger.jobs import RolloutJob
    from orchestrator.dagger.rollouts import PolicyVersionMismatch, execute_rollout
    from services.common.settings import VLMServerSettings
    from services.sim_worker.simulator import Simulator
    from services.vlm_server.app import create_vlm_app
    from services.vlm_server.model import checkpoint_version
    from tests.helpers import serve_app, wait_for_http

    newer = tmp_path / "newer"
    shutil.copytree(checkpoint, newer)
    old_version, new_version = checkpoint_version(checkpoint), checkpoint_version(newer)
    # an open server reloads only when allowed to, and only checkpoints under its reload roots
    settings = VLMServerSettings(port=0, checkpoint=str(checkpoint), auth_token=None, torch_threads=1,
                                 allow_unauthenticated_reload=True, reload_roots=[str(tmp_path)])
    sim = Simulator(cache_size=1)
    with serve_app(create_vlm_app(settings)) as url:
        wait_for_http(f"{url}/readyz", timeout=60)
        assert served_version(url) == old_version
        answer = reload_vlm(url, newer, new_version)
        assert answer["reloaded"] and answer["model_version"] == new_version == served_version(url)
        assert reload_vlm(url, newer, new_version)["reloaded"] is False  # already served: no reload
        job = RolloutJob(run="v", iteration=1, task_seed=3, init_seed=0, checkpoint=str(checkpoint),
                         out_dir=str(tmp_path / "rollouts"), p=1.0, max_steps=2, image_size=64,
                         model_version=old_version)
        with pytest.raises(PolicyVersionMismatch, match="reload the vlm_server"):
            execute_rollout(job, sim, HttpPolicyClient(url))
        with pytest.raises(ServiceError, match="refused to load"):
            reload_vlm(url, tmp_path / "no-such-checkpoint")
    sim.close()
    assert not list((tmp_path / "rollouts").iterdir())  # the failed attempt left nothing
    with pytest.raises(ServiceError, match="does not answer"):
        reload_vlm(f"http://127.0.0.1:{free_port()}", newer)


def test_reload_vlm_sends_the_workers_token_to_a_protected_vlm_server(tmp_path, checkpoint, monkeypatch):
    import shutil

    from orchestrator.clients import ServiceError, reload_vlm, served_version
    from orchestrator.settings import WorkerSettings
    from services.common.settings import VLMServerSettings, load_settings
    from services.vlm_server.app import create_vlm_app
    from services.vlm_server.model import checkpoint_version
    from tests.helpers import serve_app, wait_for_http

    newer = tmp_path / "newer"
    shutil.copytree(checkpoint, newer)
    monkeypatch.setenv("REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN", "s3cret")
    worker = load_settings(WorkerSettings)
    assert worker.service_token() == "s3cret"
    assert worker.to_env()["REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN"] == "s3cret"  # child workers get the value
    settings = VLMServerSettings(port=0, checkpoint=str(checkpoint), auth_token="s3cret", torch_threads=1,
                                 reload_roots=[str(tmp_path)])
    with serve_app(create_vlm_app(settings)) as url:
        wait_for_http(f"{url}/healthz", timeout=60)
        with pytest.raises(ServiceError, match="refused the bearer token.*REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN"):
            reload_vlm(url, newer)
        with pytest.raises(ServiceError, match="401"):
            reload_vlm(url, newer, token="wrong")
        answer = reload_vlm(url, newer, checkpoint_version(newer), token=worker.service_token())
        assert answer["reloaded"] and served_version(url, token="s3cret") == checkpoint_version(newer)


@needs_redis
def test_api_starts_a_dagger_run_as_a_process_and_reports_it(tmp_path, checkpoint, tok, monkeypatch, live_server):
    import httpx

    from orchestrator.api import create_orchestrator_app
    from orchestrator.settings import OrchestratorSettings

    for key, value in settings_for(tok, heartbeat_ttl_s=5).to_env().items():  # what the run's processes read
        monkeypatch.setenv(key, value)
    monkeypatch.setenv("MUJOCO_GL", "egl")
    settings = OrchestratorSettings(port=0, redis_url=REDIS_DB_URL, redis_prefix=f"test-{tok}",
                                    runs_dir=str(tmp_path / "runs"))
    base = live_server(create_orchestrator_app(settings))
    body = {"name": f"api-{tok}", "trajectories": 1, "init": str(checkpoint), "tasks": "seeds:3-8",
            "init_seeds": 1, "max_steps": 2, "image_size": 64, "batch_size": 4, "lr": 1e-3, "eval_tasks": 1,
            "eval_max_steps": 1, "eval_modes": ["propose"]}
    bad = httpx.post(f"{base}/v1/dagger/runs", json={**body, "init": str(tmp_path / "nope")})
    assert bad.status_code == 422 and "is not a checkpoint directory" in bad.json()["error"]
    assert httpx.get(f"{base}/v1/dagger/runs/nothing-here").status_code == 404
    resp = httpx.post(f"{base}/v1/dagger/runs", json=body, timeout=10)
    assert resp.status_code == 202, resp.text
    run_id = resp.json()["run_id"]
    assert httpx.post(f"{base}/v1/dagger/runs", json=body, timeout=10).status_code == 409  # running
    deadline = time.monotonic() + 180
    while True:
        doc = httpx.get(f"{base}/v1/dagger/runs/{run_id}", timeout=10).json()
        if doc["status"] not in ("starting", "running"):
            break
        assert time.monotonic() < deadline, doc
        time.sleep(0.5)
    assert doc["status"] == "completed", doc
    assert doc["iterations"]["1"]["phases"] == list(PHASES)
    assert "| w/o reflect@test |" in doc["table"]


@needs_redis
def test_two_lora_iterations_without_reflect_data(tmp_path, checkpoint, tok):
    """--lora --no-reflect-data over two iterations: the expert data and the samples
    lose their reflect examples; iteration 2 trains a new adapter over iteration 1's
    merged; the table has the "w/o reflect" row for both iterations. --expert-examples 1
    draws one expert example into each round beside all of its DAgger samples."""
    expert = make_expert_data(tmp_path, checkpoint)
    config = small_config(tmp_path / "runs" / f"lora-{tok}", checkpoint, iterations=2, trajectories=1, lora=True,
                          lora_rank=4, reflect_data=False, data=(str(expert),), max_steps=2, eval_max_steps=1,
                          expert_examples=1)
    summary = run_dagger(config, settings_for(tok, heartbeat_ttl_s=5), progress=False)
    run = tmp_path / "runs" / f"lora-{tok}"
    kept = json.loads((run / "expert_data" / "0" / "llava.json").read_text())
    assert kept and {e["kind"] for e in kept} == {"propose"}
    for k in (1, 2):
        iteration = json.loads((run / f"iter_{k}" / "summary.json").read_text())
        assert set(iteration["variants"]) == {"w/o reflect"}
        assert set(iteration["training"]["kinds"]) == {"propose"}
        assert (run / f"iter_{k}" / "checkpoint" / "adapter_config.json").exists()
        samples = sum(len(json.loads((run / f"iter_{i}" / "dataset" / "llava.json").read_text()))
                      for i in range(1, k + 1))
        assert iteration["training"]["train_examples"] == 1 + samples
    assert (run / "iter_2" / "init_merged" / "model.safetensors").exists()
    assert summary["iterations"][1]["policy"] == str(run / "iter_1" / "checkpoint")
    assert summary["table"].splitlines()[2].startswith("| w/o reflect | ")


def make_expert_data(tmp_path, checkpoint):
    """A one-episode expert dataset in collect's layout (a job directory is one)."""
    return expert_rollout(tmp_path / "expert", 4, checkpoint=str(checkpoint))


def test_refused_percent_and_a_table_of_it_read_from_each_iterations_results(tmp_path):
    def episode(mode, executed, task=1):
        return {"mode": mode, "task": {"seed": task}, "init_seed": 0,
                "steps": [{"action": "pick up red", "executed": e} for e in executed]}

    assert refused_percent([episode("propose", [True, False]), episode("propose", [False, False])]) == 75.0
    assert refused_percent([]) is None
    eval_dir = tmp_path / "iter_1" / "eval"
    eval_dir.mkdir(parents=True)
    rows = [episode("propose", [True, True, True, False]), episode("reflect-sim", [True, True])]
    (eval_dir / "results.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"torn')
    summary = {"run": "r", "iteration": 1, "evaluation": {"eval_dir": str(eval_dir)}, "variants": {
        variant_name(True, mode): {"mode": mode, "success_rate": 1.0, "success_std": 0.0, "seeds": 1}
        for mode in ("propose", "reflect-sim")}}
    lines = variant_table([summary], metric="refused").splitlines()
    assert lines[2:] == ["| w/o reflect@test | 25.0 |", "| reflect w/ sim | 0.0 |"]
    with pytest.raises(ValueError, match="unknown table metric 'speed'; expected one of success, refused"):
        variant_table([summary], metric="speed")


def finished_run(run_dir, checkpoint) -> DaggerConfig:
    """A run whose one iteration has finished without an evaluation (--eval-tasks 0),
    its phases recorded as the loop records them; iteration 1's checkpoint is ``checkpoint``."""
    config = small_config(run_dir, checkpoint, eval_tasks=0)
    state = DaggerState.open(config)
    state.mark(1, "enqueue", jobs=[], policy=str(checkpoint), policy_version="v0")
    state.mark(1, "rollouts", complete=2, failed=[], wall_s=1.0, rollouts_per_min=120.0)
    state.mark(1, "aggregate", dataset={"episodes": 2}, train_data=[], expert_data=[], kinds=["propose"])
    state.mark(1, "train", checkpoint=str(checkpoint), model_version="v1", steps=1)
    state.mark(1, "reload", skipped="no --vlm-url")
    state.mark(1, "evaluate", skipped="--eval-tasks 0")
    state.data.update(status="completed")
    state.save()
    return config


def test_dagger_eval_adds_modes_and_iteration_0_to_a_finished_run_without_rerunning_episodes(tmp_path, checkpoint,
                                                                                            capsys):
    from orchestrator.cli import main

    run = tmp_path / "run"
    finished_run(run, checkpoint)
    base = ["dagger-eval", str(run), "--tasks", "1", "--max-steps", "2", "--quiet"]
    assert main(base + ["--iteration", "0", "--iteration", "1", "--modes", "propose"]) == 0
    assert "| w/o reflect@test | " in capsys.readouterr().out
    assert main(base + ["--modes", "propose,reflect-sim"]) == 0  # default: the last iteration
    results = [json.loads(line) for line in (run / "iter_1" / "eval" / "results.jsonl").read_text().splitlines()]
    assert sorted(r["mode"] for r in results) == ["propose", "reflect-sim"]  # propose's episode not run again
    state = json.loads((run / "state.json").read_text())
    evaluation = state["iterations"]["1"]["phases"]["evaluate"]
    assert set(evaluation["modes"]) == {"propose", "reflect-sim"} and len(evaluation["added"]) == 2
    assert evaluation["added"][1]["modes"] == ["propose", "reflect-sim"] and evaluation["added"][1]["tasks"] == 1
    eval_summary = json.loads((run / "iter_1" / "eval" / "summary.json").read_text())
    assert set(eval_summary["modes"]) == {"propose", "reflect-sim"}  # every episode of the directory
    assert json.loads((run / "iter_0" / "summary.json").read_text())["policy"] == str(checkpoint)
    table = (run / "table.md").read_text().splitlines()
    assert table[0] == "| variant | iter 0 | iter 1 |"
    assert table[2].startswith("| w/o reflect@test | ") and table[3].startswith("| reflect w/ sim | - | ")
    assert json.loads((run / "summary.json").read_text())["table"] == "\n".join(table)
    from orchestrator.dagger.report import load_run

    assert [s["iteration"] for s in load_run(run)] == [0, 1]


def test_a_stopped_dagger_eval_records_the_episodes_it_finished_and_a_rerun_runs_only_the_rest(tmp_path,
                                                                                                 checkpoint):
    import threading
    import time

    from orchestrator.dagger.config import EvalSpec
    from orchestrator.dagger.evaluation import add_evaluation

    run = tmp_path / "run"
    finished_run(run, checkpoint)
    spec = EvalSpec(modes=("propose",), tasks=4, max_steps=2)
    settings = settings_for("no-redis-needed")
    results = run / "iter_0" / "eval" / "results.jsonl"
    stop = threading.Event()

    def stop_after_the_first_episode():  # as the CLI's SIGTERM handler does
        deadline = time.monotonic() + 120
        while not (results.exists() and results.read_text().strip()) and time.monotonic() < deadline:
            time.sleep(0.01)
        stop.set()

    watcher = threading.Thread(target=stop_after_the_first_episode)
    watcher.start()
    summary = add_evaluation(run, [0, 1], spec, settings, progress=False, stop=stop, stop_grace_s=0.0)
    watcher.join()
    assert summary["stopped"] is True
    finished = [json.loads(line) for line in results.read_text().splitlines()]
    assert 1 <= len(finished) < 4  # the episodes finished before the stop, not the ones after it
    recorded = json.loads((run / "state.json").read_text())["iterations"]["0"]["phases"]["evaluate"]
    assert recorded["modes"]["propose"]["episodes"] == len(finished)  # what it has is the iteration's evaluation
    assert not (run / "iter_1" / "eval" / "results.jsonl").exists()  # no later iteration once stopped
    summary = add_evaluation(run, [0, 1], spec, settings, progress=False)
    assert summary["stopped"] is False
    again = [json.loads(line) for line in results.read_text().splitlines()]
    assert len(again) == 4 and again[: len(finished)] == finished  # the finished ones were not run again
    assert (run / "iter_1" / "eval" / "results.jsonl").exists()


def test_dagger_eval_refuses_an_unfinished_iteration_a_running_run_and_a_directory_that_is_no_run(tmp_path,
                                                                                                checkpoint):
    from orchestrator.dagger.config import EvalSpec
    from orchestrator.dagger.evaluation import add_evaluation

    run = tmp_path / "run"
    finished_run(run, checkpoint)
    spec = EvalSpec(modes=("propose",), tasks=1, max_steps=1)
    settings = settings_for("no-redis-needed")
    with pytest.raises(DaggerError, match=r"iteration 2 of .* has not finished \(phases done: none; the run has 1\)"):
        add_evaluation(run, [2], spec, settings, progress=False)
    state = json.loads((run / "state.json").read_text())
    (run / "state.json").write_text(json.dumps({**state, "status": "running"}))  # this process's pid and host
    with pytest.raises(DaggerError, match="is running .*add evaluations once it has stopped"):
        add_evaluation(run, [1], spec, settings, progress=False)
    with pytest.raises(DaggerError, match="holds no state.json: not a DAgger run directory"):
        add_evaluation(tmp_path, [1], spec, settings, progress=False)
    with pytest.raises(ValueError, match=r"eval tasks must be 1..100 .*got 0"):
        EvalSpec(modes=("propose",), tasks=0)
    with pytest.raises(ValueError, match=r"unknown eval mode\(s\) \['fly'\]"):
        EvalSpec(modes=("fly",), tasks=1)


def test_an_export_keeps_checkpoints_and_episodes_takes_more_evaluations_elsewhere_and_cannot_be_resumed(
        tmp_path, checkpoint, capsys):
    import shutil

    from orchestrator.cli import main
    from services.vlm_server.model import checkpoint_version

    run = tmp_path / "runs" / "run"
    config = finished_run(run, checkpoint)
    trained = run / "iter_1" / "checkpoint"
    shutil.copytree(checkpoint, trained)
    (trained / "resume").mkdir()
    (trained / "resume" / "optimizer.pt").write_bytes(b"x" * 1000)
    for bulky in ("rollouts/t3_s0", "dataset"):
        (run / "iter_1" / bulky).mkdir(parents=True)
        (run / "iter_1" / bulky / "llava.json").write_text("[]")
    state = json.loads((run / "state.json").read_text())
    state["iterations"]["1"]["phases"]["train"].update(checkpoint=str(trained),
                                                       model_version=checkpoint_version(trained))
    state["iterations"]["2"] = {"phases": {"enqueue": {"jobs": []}}}  # unfinished: not exported
    (run / "state.json").write_text(json.dumps(state))
    base = ["--tasks", "1", "--max-steps", "2", "--quiet"]
    assert main(["dagger-eval", str(run), "--modes", "propose", *base]) == 0

    export = tmp_path / "results" / "run"
    assert main(["dagger-export", str(run), "--out", str(export)]) == 0
    said = capsys.readouterr().out
    kept = sorted(str(f.relative_to(export)) for f in export.rglob("*") if f.is_file() and f.name != ".state.lock")
    assert f"exported iterations 1 of {run.resolve()} to {export}: {len(kept)} files" in said
    assert not [f for f in kept if "resume" in f or "rollouts" in f or "dataset" in f]
    assert {"state.json", "summary.json", "table.md", "iter_1/summary.json", "iter_1/eval/results.jsonl",
            "iter_1/checkpoint/model.safetensors"} <= set(kept)
    exported = json.loads((export / "state.json").read_text())
    assert exported["status"] == "exported" and list(exported["iterations"]) == ["1"]
    assert exported["exported"]["from"] == str(run.resolve())

    shutil.rmtree(run)  # the export stands alone: its own checkpoint, its episodes not run again
    # its summaries still name the run's episode directory, gone now: the tables read the one beside them
    assert main(["dagger-table", str(export), "--metric", "refused"]) == 0
    assert re.search(r"^\| w/o reflect@test \| \d+\.\d \|$", capsys.readouterr().out, re.M)
    assert main(["dagger-table", str(export), "--phases"]) == 0
    phases = capsys.readouterr().out.splitlines()
    assert phases[0].startswith("| run | iter | rollouts min | rollouts/min (workers) | states | train examples |")
    # the fabricated phases: 1 s of rollouts at 120 a minute, 1 training step; the evaluation's time measured
    assert re.fullmatch(r"\| run \| 1 \| 0\.0 \| 120\.0 \| - \| - \| 1 \| - \| - \| "
                        r"propose 1 eps, \d+\.\d s/ep; \d+\.\d min in all \|", phases[2]), phases[2]
    assert main(["dagger-eval", str(export), "--modes", "propose,reflect-sim", *base]) == 0
    results = [json.loads(line) for line in (export / "iter_1" / "eval" / "results.jsonl").read_text().splitlines()]
    assert sorted(r["mode"] for r in results) == ["propose", "reflect-sim"]
    assert main(["dagger-table", str(export)]) == 0
    assert "| reflect w/ sim |" in capsys.readouterr().out
    with pytest.raises(DaggerError, match="is an export of the DAgger run .* not more iterations"):
        DaggerState.open(dataclasses.replace(config, out_dir=str(export)))

    (export / "iter_1" / "checkpoint" / "model.safetensors").write_bytes(b"other weights")
    assert main(["dagger-eval", str(export), "--modes", "propose", *base]) == 2
    assert "is not the checkpoint iteration 1 trained" in capsys.readouterr().err
    assert main(["dagger-export", str(export), "--out", str(export)]) == 2
    assert "another directory than the run itself" in capsys.readouterr().err


def test_exporting_again_adds_the_new_iterations_and_keeps_what_was_evaluated_in_the_export(tmp_path, checkpoint,
                                                                                         capsys):
    import shutil

    from orchestrator.cli import main
    from services.vlm_server.model import checkpoint_version

    run = tmp_path / "runs" / "run"
    finished_run(run, checkpoint)
    state = json.loads((run / "state.json").read_text())
    for k in (1, 2):
        trained = run / f"iter_{k}" / "checkpoint"
        shutil.copytree(checkpoint, trained)
        phases = json.loads(json.dumps(state["iterations"]["1"]["phases"]))
        phases["train"].update(checkpoint=str(trained), model_version=checkpoint_version(trained))
        state["iterations"][str(k)] = {"phases": phases}
    done_2 = state["iterations"].pop("2")  # iteration 2 finishes after the first export
    (run / "state.json").write_text(json.dumps(state))
    base = ["--tasks", "1", "--max-steps", "2", "--quiet"]
    export = tmp_path / "results" / "run"
    assert main(["dagger-export", str(run), "--out", str(export)]) == 0
    assert main(["dagger-eval", str(export), "--iteration", "1", "--modes", "reflect-sim", *base]) == 0
    in_export = (export / "iter_1" / "eval" / "results.jsonl").read_text()
    assert [json.loads(line)["mode"] for line in in_export.splitlines()] == ["reflect-sim"]

    state["iterations"]["2"], state["config"]["iterations"] = done_2, 2
    (run / "state.json").write_text(json.dumps(state))
    assert main(["dagger-eval", str(run), "--iteration", "2", "--modes", "propose", *base]) == 0
    capsys.readouterr()
    assert main(["dagger-export", str(run), "--out", str(export)]) == 0
    said = capsys.readouterr().out
    assert "exported iterations 2 of" in said and "kept iterations 1 as the export holds them" in said
    assert (export / "iter_1" / "eval" / "results.jsonl").read_text() == in_export  # not copied over
    assert (export / "iter_2" / "checkpoint" / "model.safetensors").is_file()
    merged = json.loads((export / "state.json").read_text())
    assert list(merged["iterations"]) == ["1", "2"] and merged["exported"]["iterations"] == [1, 2]
    assert set(merged["iterations"]["1"]["phases"]["evaluate"]["modes"]) == {"reflect-sim"}
    assert merged["config"]["iterations"] == 2 and merged["status"] == "exported"
    table = (export / "table.md").read_text()
    assert table.startswith("| variant | iter 1 | iter 2 |") and "| reflect w/ sim |" in table
    assert "| w/o reflect@test | - |" in table

    state["iterations"]["1"]["phases"]["train"]["model_version"] = "other-weights"
    (run / "state.json").write_text(json.dumps(state))
    assert main(["dagger-export", str(run), "--out", str(export)]) == 2
    assert "iteration 1 of the run trained other-weights" in capsys.readouterr().err
    state["fingerprint"] = "another-run"
    (run / "state.json").write_text(json.dumps(state))
    assert main(["dagger-export", str(run), "--out", str(export)]) == 2
    assert "is an export of another DAgger run" in capsys.readouterr().err
    other = tmp_path / "runs" / "other"
    finished_run(other, checkpoint)
    assert main(["dagger-export", str(export), "--out", str(other)]) == 2
    assert "holds a DAgger run, not an export" in capsys.readouterr().err
    assert json.loads((export / "state.json").read_text()) == merged  # nothing written by the refusals


def test_two_evaluations_of_one_run_at_once_keep_both_records(tmp_path, checkpoint, monkeypatch):
    import orchestrator.dagger.evaluation as evaluation
    from orchestrator.dagger.config import EvalSpec
    from orchestrator.dagger.evaluation import add_evaluation

    run = tmp_path / "run"
    finished_run(run, checkpoint)
    spec = EvalSpec(modes=("propose",), tasks=1, max_steps=1)
    settings = settings_for("no-redis-needed")
    evaluate_policy = evaluation.evaluate_policy

    def with_another_evaluation_meanwhile(checkpoint_, version, spec_, out_dir, *args):
        if out_dir.parent.name == "iter_1":  # iteration 0's evaluation starts and ends while 1's runs
            add_evaluation(run, [0], spec, settings, progress=False)
        return evaluate_policy(checkpoint_, version, spec_, out_dir, *args)

    monkeypatch.setattr(evaluation, "evaluate_policy", with_another_evaluation_meanwhile)
    summary = add_evaluation(run, [1], spec, settings, progress=False)
    state = json.loads((run / "state.json").read_text())
    assert "evaluate" in state["iterations"]["0"]["phases"] and "modes" in state["iterations"]["1"]["phases"][
        "evaluate"]
    assert [i["iteration"] for i in summary["iterations"]] == [0, 1]
    assert (run / "table.md").read_text().startswith("| variant | iter 0 | iter 1 |")


def test_a_table_cell_on_fewer_episodes_than_the_rest_says_how_many():
    def iteration(k, rates):
        return {"run": "r", "iteration": k, "variants": {
            variant_name(True, mode): {"mode": mode, "success_rate": rate, "success_std": 0.0, "seeds": 1,
                                       "episodes": n} for mode, (rate, n) in rates.items()}}

    table = variant_table([iteration(0, {"propose": (2.0, 100), "reflect-diffusion": (5.0, 20)}),
                           iteration(3, {"propose": (5.0, 100), "reflect-diffusion": (4.0, 100)})])
    assert table.splitlines()[2:] == ["| w/o reflect@test | 2.0 | 5.0 |",
                                      "| reflect w/ diffusion | 5.0 (n=20) | 4.0 |"]
    # as many cells on 100 as on 91: the smaller count is the one marked
    table = variant_table([iteration(1, {"propose": (5.0, 100), "reflect-diffusion": (5.5, 91)})])
    assert table.splitlines()[2:] == ["| w/o reflect@test | 5.0 |", "| reflect w/ diffusion | 5.5 (n=91) |"]


def test_api_adds_an_evaluation_to_a_stopped_run_as_a_process(tmp_path, checkpoint, monkeypatch, live_server):
    import httpx

    from orchestrator.api import create_orchestrator_app
    from orchestrator.settings import OrchestratorSettings

    monkeypatch.setenv("MUJOCO_GL", "egl")
    finished_run(tmp_path / "runs" / "dagger" / "done", checkpoint)
    settings = OrchestratorSettings(port=0, redis_url=REDIS_DB_URL, redis_prefix="test-dagger-eval",
                                    runs_dir=str(tmp_path / "runs"))
    base = live_server(create_orchestrator_app(settings))
    url = f"{base}/v1/dagger/runs/done/evaluations"
    body = {"iterations": [0, 1], "modes": ["propose"], "tasks": 1, "max_steps": 1}
    assert httpx.post(f"{base}/v1/dagger/runs/nothing/evaluations", json=body).status_code == 404
    bad = httpx.post(url, json={**body, "iterations": [2]})
    assert bad.status_code == 422 and "iteration 2 of" in bad.json()["error"] and "has not finished" in bad.text
    bad = httpx.post(url, json={**body, "modes": ["fly"]})
    assert bad.status_code == 422 and "unknown eval mode(s) ['fly']" in bad.json()["error"]
    assert httpx.post(url, json={**body, "tasks": 0}).status_code == 422
    resp = httpx.post(url, json=body, timeout=10)
    assert resp.status_code == 202, resp.text
    assert "--iteration 0 --iteration 1" in resp.json()["command"]
    assert httpx.post(url, json=body, timeout=10).status_code == 409  # one evaluation at a time
    deadline = time.monotonic() + 180
    while (doc := httpx.get(f"{base}/v1/dagger/runs/done", timeout=10).json())["evaluation"]["status"] == "running":
        assert time.monotonic() < deadline, doc
        time.sleep(0.5)
    assert doc["evaluation"]["status"] == "completed", doc
    assert doc["table"].splitlines()[0] == "| variant | iter 0 | iter 1 |"
    assert doc["iterations"]["0"]["phases"] == ["evaluate"]


@needs_redis
def test_a_restored_export_makes_its_rollouts_again_keeps_its_training_and_goes_on(tmp_path, checkpoint, tok,
                                                                                   monkeypatch, capsys):
    """The export of a finished iteration, its run directory gone: ``dagger-restore``
    makes a run that rolls iteration 1 out again (the same jobs, the same policy: the
    same samples), does not train it again, and trains iteration 2 on both rounds."""
    import shutil

    import services.vlm_server.train as training
    from orchestrator.cli import main
    from orchestrator.dagger.export import export_run
    from orchestrator.dagger.report import RESTORE_COMPARED
    from orchestrator.dagger.restore import config_of
    from tests.fixtures import save_tiny_vlm

    settings = settings_for(tok)
    first = small_config(tmp_path / "runs" / "first", checkpoint, eval_tasks=0)
    run_dagger(first, settings, progress=False)
    recorded = json.loads((tmp_path / "runs" / "first" / "state.json").read_text())["iterations"]["1"]["phases"]
    export = tmp_path / "results" / "run"
    export_run(tmp_path / "runs" / "first", export)
    shutil.rmtree(tmp_path / "runs" / "first")

    restored = tmp_path / "elsewhere" / "again"
    assert main(["dagger-restore", str(export), "--out", str(restored)]) == 0
    said = capsys.readouterr().out
    assert f"restored iterations 1 of {export} into {restored}" in said and "--iterations 2" in said
    state = json.loads((restored / "state.json").read_text())
    assert list(state["iterations"]["1"]["phases"]) == ["train", "reload", "evaluate"]
    assert state["iterations"]["1"]["phases"]["train"]["checkpoint"] == str(restored / "iter_1" / "checkpoint")
    assert (restored / "iter_1" / "checkpoint" / "model.safetensors").is_file()
    assert main(["dagger-table", str(restored)]) == 0  # the restored run's table before it goes on
    capsys.readouterr()
    assert main(["dagger-restore", str(export), "--out", str(restored)]) == 2  # not over a run
    assert "holds a DAgger run already" in capsys.readouterr().err
    assert main(["dagger-restore", str(restored), "--out", str(tmp_path / "x")]) == 2
    assert "is a DAgger run, not an export" in capsys.readouterr().err
    other = tmp_path / "other"
    save_tiny_vlm(other, "other", seed=5)
    assert main(["dagger-restore", str(export), "--out", str(tmp_path / "y"), "--init", str(other)]) == 2
    assert "the run started from" in capsys.readouterr().err and not (tmp_path / "y").exists()

    trained = []
    real_train = training.train
    monkeypatch.setattr(training, "train", lambda config, **kw: trained.append(config) or real_train(config, **kw))
    go_on = dataclasses.replace(config_of(state["config"]), iterations=2)
    run_dagger(go_on, settings, progress=False)
    again = json.loads((restored / "state.json").read_text())["iterations"]
    assert [Path(c.out) for c in trained] == [restored / "iter_2" / "checkpoint"]  # iteration 1 not trained again
    remade = again["1"]["phases"]["aggregate"]["dataset"]
    assert {f: remade[f] for f in RESTORE_COMPARED["dataset"]} == {
        f: recorded["aggregate"]["dataset"][f] for f in RESTORE_COMPARED["dataset"]}  # the same samples
    summary = json.loads((restored / "iter_1" / "summary.json").read_text())
    assert summary["restored"]["differences"] == [] and summary["dataset"]["steps"] > 0
    assert {str(restored / "iter_1" / "dataset"), str(restored / "iter_2" / "dataset")} <= set(trained[0].data)
    assert again["2"]["phases"]["train"]["checkpoint"] == str(restored / "iter_2" / "checkpoint")
    # exported back into the export it came from: iteration 2 added, iteration 1 kept as the export held it
    held = json.loads((export / "state.json").read_text())["iterations"]["1"]
    assert main(["dagger-export", str(restored), "--out", str(export)]) == 0
    exported = json.loads((export / "state.json").read_text())
    assert list(exported["iterations"]) == ["1", "2"] and exported["iterations"]["1"] == held
    assert (export / "iter_2" / "checkpoint" / "model.safetensors").is_file()
