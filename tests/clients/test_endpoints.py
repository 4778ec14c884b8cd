"""Every public endpoint of the four services called once through the client package
(``reflectvlm_client``), each answer a typed model: real servers under uvicorn on
loopback (the sim worker; the VLM server with the shipped ``models/vlm-default``, whose
tower reads concepts; the dynamics server with the tiny pipeline; the orchestrator with
an in-process simulator and the real Redis)."""

from __future__ import annotations

import os
import signal
import uuid
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402
import reflectvlm_client as rc  # noqa: E402
from reflectvlm_client import (  # noqa: E402
    DynamicsServerClient,
    OrchestratorClient,
    ServiceError,
    SimWorkerClient,
    VLMServerClient,
)

from orchestrator.up import redis_answers  # noqa: E402
from services.common.settings import DynamicsServerSettings, SimWorkerSettings, VLMServerSettings  # noqa: E402
from services.sim_worker.app import create_sim_app  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
SHIPPED_VLM = REPO / "models" / "vlm-default"
REDIS_URL = os.environ.get("REFLECTVLM_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
TASK = rc.TaskSpec(seed=3)  # a small board the expert solves in a few steps
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TOKEN = "s3cret"


@pytest.fixture(scope="module")
def board():
    """A reset of TASK and the expert's first action, from the simulator in process."""
    sim = Simulator(cache_size=1)
    first = sim.reset(TASK, 0, (64, 64))
    action = sim.expert(TASK, first.state).action
    sim.close()
    return first, action


def test_sim_worker(live_server) -> None:
    url = live_server(create_sim_app(SimWorkerSettings(port=0, auth_token=TOKEN), simulator=Simulator(cache_size=1)))
    with SimWorkerClient(url, token=TOKEN, retries=0) as sim:
        assert sim.health().status == "ok"
        assert sim.ready() == rc.ReadinessResponse(status="ready")
        first = sim.reset(TASK, 0, (48, 32))
        assert isinstance(first, rc.ResetResponse) and (first.image.width, first.image.height) == (48, 32)
        expert = sim.expert(TASK, first.state)
        assert isinstance(expert, rc.ExpertResponse) and expert.action in expert.acceptable
        step = sim.step(TASK, first.state, expert.action, 32)
        assert isinstance(step, rc.StepResponse) and step.executed and step.image.width == 32
        plan = sim.rollout(TASK, first.state, [expert.action, "done"], 32, return_frames=True)
        assert isinstance(plan, rc.RolloutResponse) and plan.executed[0] and len(plan.frames) == 2
        described = sim.describe({"seed": 3})  # a plain mapping is a task too
        assert isinstance(described, rc.DescribeResponse) and sorted(described.colors) == sorted(first.colors)


def test_vlm_server(live_server, board, tmp_path) -> None:
    from services.vlm_server.app import create_vlm_app

    first, action = board
    settings = VLMServerSettings(port=0, checkpoint=str(SHIPPED_VLM), auth_token=TOKEN, torch_threads=1,
                                 reload_roots=[str(SHIPPED_VLM.parent)])
    with VLMServerClient(live_server(create_vlm_app(settings)), token=TOKEN, retries=0, timeout=120) as vlm:
        assert vlm.wait_ready(timeout=120).status == "ready" and vlm.health().status == "ok"
        models = vlm.models()
        assert isinstance(models, rc.ModelList) and vlm.served_version() == models.data[0].id
        fields = {"goal_image": first.goal_image, "image": first.image, "colors": first.colors}
        proposed = vlm.propose(rc.ProposeRequest(**fields, top_k=3))
        assert isinstance(proposed, rc.PolicyResponse) and len(proposed.candidates) == 3
        assert proposed.model_version == models.data[0].id
        reflected = vlm.reflect(rc.ReflectRequest(**fields, future_image=first.image, plan=[action]))
        assert isinstance(reflected, rc.PolicyResponse) and reflected.candidates[0].action == reflected.action
        read = vlm.perceive(rc.PerceiveRequest(image=first.image, colors=first.colors))
        assert isinstance(read, rc.PerceiveResponse) and sorted(read.readings) == sorted(first.colors)
        choices = [f"pick up {c}" for c in first.colors]
        content = [rc.ChatTextPart(type="text", text="Which piece first?"),
                   rc.ChatImagePart(type="image_url", image_url=rc.ChatImageURL(url=f"data:image/png;base64,"
                                                                               f"{first.image.data}"))]
        chat = vlm.chat(rc.ChatCompletionRequest(model="any", messages=[rc.ChatMessage(role="user", content=content)],
                                              guided_choice=choices))
        assert isinstance(chat, rc.ChatCompletionResponse) and chat.choices[0].message.content in choices
        with pytest.raises(ValueError, match="OpenAI client"):
            vlm.chat({"model": "any", "messages": [{"role": "user", "content": "hi"}], "stream": True})
        reloaded = vlm.reload(str(SHIPPED_VLM))
        assert isinstance(reloaded, rc.ReloadResponse) and reloaded.model_version == reloaded.previous_version
        with pytest.raises(ServiceError) as outside:
            vlm.reload(str(tmp_path))  # not under the reload roots
        assert outside.value.status == 403


def test_dynamics_server(live_server, board, tmp_path) -> None:
    from services.dynamics_server.app import create_dynamics_app
    from tests.fixtures import tiny_dynamics

    first, action = board
    checkpoint = tmp_path / "dynamics"
    tiny_dynamics(0, steps=2).save(checkpoint)
    settings = DynamicsServerSettings(port=0, checkpoint=str(checkpoint), auth_token=None, torch_threads=1,
                                      image_max_side=128, max_inference_steps=5)
    with DynamicsServerClient(live_server(create_dynamics_app(settings)), retries=0, timeout=120) as dynamics:
        assert dynamics.wait_ready(timeout=120).status == "ready"
        imagined = dynamics.imagine(rc.ImagineRequest(image=first.image, actions=[action, "done"],
                                                   num_inference_steps=2, seed=1))
        assert isinstance(imagined, rc.ImagineResponse) and len(imagined.frames) == 2
        assert imagined.image.width == first.image.width and imagined.num_inference_steps == 2


@pytest.fixture
def orchestrator(live_server, tmp_path, monkeypatch):
    """The orchestrator API (simulator in process, a Redis prefix of its own) and its client."""
    if not redis_answers(REDIS_URL):
        pytest.skip(f"no Redis answers at {REDIS_URL}")
    from orchestrator.api import create_orchestrator_app
    from orchestrator.settings import OrchestratorSettings
    from orchestrator.store import EpisodeStore

    prefix = f"reflectvlm-test-{uuid.uuid4().hex[:8]}"
    monkeypatch.setenv("REFLECTVLM_WORKER_REDIS_PREFIX", prefix)  # what a DAgger run's processes would use
    settings = OrchestratorSettings(port=0, redis_url=REDIS_URL, redis_prefix=prefix, runs_dir=str(tmp_path / "runs"),
                                    episode_workers=1, service_retries=0, auth_token=TOKEN)
    url = live_server(create_orchestrator_app(settings, sim=Simulator(cache_size=1)))
    store = EpisodeStore(REDIS_URL, prefix=prefix)
    with OrchestratorClient(url, token=TOKEN, retries=0) as client:
        yield client, store, tmp_path / "runs"
    store.clear()
    store.close()


def test_orchestrator_episodes_and_evaluations(orchestrator) -> None:
    client, store, _runs = orchestrator
    assert client.ready().status == "ready" and client.health().status == "ok"
    created = client.create_episode(rc.EpisodeRequest(task=TASK, mode="expert", max_steps=10))
    record = client.wait_episode(created.episode_id, timeout=120, poll=0.05)
    assert isinstance(record, rc.EpisodeRecord) and record.status == "completed" and record.success, record
    assert record.steps and record.num_steps == len(record.steps) and record.model_extra["replica"]
    assert client.get_episode(created.episode_id).status == "completed"
    assert client.episode_filmstrip(created.episode_id).startswith(PNG_MAGIC)
    assert client.episode_video(created.episode_id, fps=2)[4:8] == b"ftyp"
    with pytest.raises(ServiceError) as unknown:
        client.get_episode("no-such-episode")
    assert unknown.value.status == 404 and "no-such-episode" in unknown.value.detail["error"]

    started = client.create_evaluation(rc.EvaluationRequest(modes=["expert"], tasks="seeds:3-3", max_steps=10))
    done = client.wait_evaluation(started.evaluation_id, timeout=120, poll=0.1)
    assert isinstance(done, rc.EvaluationRecord) and done.status == "completed", done
    assert done.episodes_total == 1 and done.summary["modes"]["expert"]["episodes"] == 1
    with pytest.raises(ServiceError) as finished:
        client.resume_evaluation(started.evaluation_id)
    assert finished.value.status == 409
    store.save_evaluation(started.evaluation_id, {**done.model_dump(), "status": "failed", "reason": "a test"})
    resumed = client.resume_evaluation(started.evaluation_id)
    assert resumed.evaluation_id == started.evaluation_id and resumed.status == "running"
    again = client.wait_evaluation(started.evaluation_id, timeout=120, poll=0.1)
    assert again.status == "completed" and again.resumes == 1 and again.summary["episodes_run_now"] == 0


def _stop(pid: int) -> None:
    """Stop a process the API started for the test (its own session: its group)."""
    try:
        os.killpg(pid, signal.SIGTERM)
    except ProcessLookupError:
        pass


def test_orchestrator_dagger_runs(orchestrator) -> None:
    from tests.orchestrator.dagger.test_dagger import finished_run

    client, _store, runs = orchestrator
    with pytest.raises(ServiceError) as refused:
        client.create_dagger_run("bad", init=str(runs / "nope"))
    assert refused.value.status == 422 and "is not a checkpoint directory" in refused.value.detail["error"]
    started = client.create_dagger_run("client", init=str(SHIPPED_VLM), trajectories=1, tasks="seeds:3-8",
                                       init_seeds=1, max_steps=2, image_size=64, eval_tasks=0)
    _stop(started.pid)  # the run itself is not this test's business
    assert isinstance(started, rc.DaggerRunStarted) and started.status == "running"
    assert "reflectvlm dagger" in started.command
    run = client.get_dagger_run("client")
    assert isinstance(run, rc.DaggerRun) and run.run_id == "client" and run.status in {"starting", "failed"}

    finished_run(runs / "dagger" / "done", SHIPPED_VLM)
    run = client.get_dagger_run("done")
    assert run.status == "completed" and run.iterations["1"]["phases"] and run.iterations_total == 1
    evaluation = client.add_dagger_evaluation("done", iterations=[1], modes=["propose"], tasks=1, max_steps=1)
    _stop(evaluation.pid)
    assert isinstance(evaluation, rc.DaggerEvaluationStarted) and evaluation.iterations == [1]
    assert "--iteration 1" in evaluation.command
    with pytest.raises(ServiceError) as unknown:
        client.add_dagger_evaluation("nothing-here", modes=["propose"])
    assert unknown.value.status == 404
