"""``reflect-diffusion``: Algorithm 2 with the diffusion dynamics model as the
imagination, against the real in-process simulator, a scripted policy and the tiny
dynamics model in process (``LocalDynamics``): the imagined images feed the next
proposal, the last one the reflection, the episode records them, and the futures
are the same on a rerun of the episode."""

from __future__ import annotations

import pytest

from orchestrator.episode import DirectoryFrames, future_frame, run_episode
from orchestrator.planners import PLANNERS, create_planner
from orchestrator.planners.diffusion import imagination_seed
from services.common.actions import legal_actions
from services.common.schemas import ActionCandidate, PolicyResponse, ProposeRequest, ReflectRequest, TaskSpec
from services.dynamics_server.service import LocalDynamics
from services.sim_worker.simulator import Simulator
from tests.fixtures import tiny_dynamics as tiny_model

TASK = TaskSpec(seed=3)


class ScriptedPolicy:
    """Proposes ``pick up`` / ``put down`` of the first colour in turn; keeps the plan's first action."""

    def __init__(self):
        self.proposals: list[ProposeRequest] = []
        self.reflections: list[ReflectRequest] = []

    def _answer(self, best: str, colors: list[str]) -> PolicyResponse:
        ranked = [best] + [a for a in legal_actions(colors) if a != best]
        return PolicyResponse(action=best, model_version="scripted", latency_ms=0.0,
                              candidates=[ActionCandidate(action=a, logprob=-float(i)) for i, a in enumerate(ranked)])

    def propose(self, request: ProposeRequest) -> PolicyResponse:
        self.proposals.append(request)
        verb = "pick up" if len(request.history) % 2 == 0 else "put down"
        return self._answer(f"{verb} {request.colors[0]}", request.colors)

    def reflect(self, request: ReflectRequest) -> PolicyResponse:
        self.reflections.append(request)
        return self._answer(request.plan[0], request.colors)


def run(sim, dynamics, tmp_path, name: str):
    policy = ScriptedPolicy()
    planner = create_planner("reflect-diffusion", policy=policy, dynamics=dynamics, sim=sim, horizon=2, seed=0,
                             num_inference_steps=2)
    frames = DirectoryFrames(tmp_path / name)
    record = run_episode(sim, planner, TASK, 0, max_steps=2, frames=frames)
    return record, policy, frames


def test_reflect_diffusion_runs_an_episode_and_records_imagined_frames(tmp_path) -> None:
    assert PLANNERS["reflect-diffusion"].needs == frozenset({"policy", "dynamics"})
    dynamics = LocalDynamics(tiny_model(0))
    sim = Simulator(cache_size=1)
    try:
        record, policy, frames = run(sim, dynamics, tmp_path, "a")
        again, _, frames_again = run(sim, dynamics, tmp_path, "b")
    finally:
        sim.close()
    assert record.status == "completed" and record.num_steps == 2
    assert record.model_versions == {"vlm": "scripted", "dynamics": "untrained"}
    for step in record.steps:
        assert step.imagined and len(step.plan) == 2 and {"vlm", "imagination"} <= step.timings.keys()
    # per step: H proposals, the second on the imagined image; one reflection on the last imagined image
    assert len(policy.proposals) == 4 and len(policy.reflections) == 2
    first, second = policy.proposals[:2]
    assert second.image != first.image and second.history == first.history + [record.steps[0].plan[0]]
    future = frames.get(future_frame(0))
    assert future is not None and policy.reflections[0].future_image == future
    assert (future.width, future.height) == (224, 224)
    # the same episode imagines the same futures
    for index in range(2):
        assert frames.get(future_frame(index)) == frames_again.get(future_frame(index))
    assert frames.get(future_frame(0)) != frames.get(future_frame(1))
    assert again.steps[0].plan == record.steps[0].plan


def test_without_a_dynamics_client_the_error_says_what_is_missing() -> None:
    with pytest.raises(ValueError, match="needs the dynamics role"):
        create_planner("reflect-diffusion", policy=ScriptedPolicy(), sim=None, horizon=2)


def test_imagination_seeds_differ_by_episode_step_and_imagined_step() -> None:
    seeds = {imagination_seed(0, 3, 0, step, k) for step in range(3) for k in range(3)}
    assert len(seeds) == 9 and all(0 <= s < 2**31 for s in seeds)
    assert imagination_seed(0, 3, 0, 1, 1) == imagination_seed(0, 3, 0, 1, 1) != imagination_seed(1, 3, 0, 1, 1)
    assert imagination_seed(0, 3, 0, 1, 1) != imagination_seed(0, 3, 1, 1, 1)
