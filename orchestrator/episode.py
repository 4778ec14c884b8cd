"""The episode loop: reset, ask the planner, step the simulator, until success,
``done`` or the step limit."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field

from services.common.actions import DONE
from services.common.schemas import TaskSpec

from .clients import SimClient
from .planners.base import Observation, Planner

HISTORY_LENGTH = 10  # the paper's prompt shows the last 10 executed actions
MAX_STEPS = 50


@dataclass
class StepRecord:
    index: int
    action: str
    executed: bool
    reason: str | None
    proposed: str | None = None
    plan: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)


@dataclass
class EpisodeRecord:
    mode: str
    task: dict
    init_seed: int
    status: str = "running"  # running, completed, failed
    success: bool = False
    steps: list[StepRecord] = field(default_factory=list)
    num_pieces: int = 0
    reason: str | None = None
    wall_s: float = 0.0
    model_versions: dict[str, str] = field(default_factory=dict)

    @property
    def num_steps(self) -> int:
        return len(self.steps)

    def time_by_component(self) -> dict[str, float]:
        totals: dict[str, float] = {}
        for step in self.steps:
            for name, seconds in step.timings.items():
                totals[name] = totals.get(name, 0.0) + seconds
        return totals

    def to_json(self) -> dict:
        out = asdict(self)
        out["num_steps"] = self.num_steps
        out["time_s"] = self.time_by_component()
        return out


def run_episode(
    sim: SimClient,
    planner: Planner,
    task: TaskSpec,
    init_seed: int,
    max_steps: int = MAX_STEPS,
    image_size: tuple[int, int] | None = None,
) -> EpisodeRecord:
    record = EpisodeRecord(mode=planner.mode, task=task.model_dump(), init_seed=init_seed)
    started = time.perf_counter()
    reset = sim.reset(task, init_seed, image_size)
    record.num_pieces = len(reset.colors)
    state, image, history = reset.state, reset.image, []
    success = False
    for index in range(max_steps):
        obs = Observation(task, init_seed, state, reset.goal_image, image, history[-HISTORY_LENGTH:],
                          reset.colors, index)
        decision = planner.act(obs)
        record.model_versions.update(decision.model_versions)
        sim_started = time.perf_counter()
        result = sim.step(task, state, decision.action, image_size)
        timings = dict(decision.timings)
        timings["sim"] = timings.get("sim", 0.0) + time.perf_counter() - sim_started
        record.steps.append(
            StepRecord(index, decision.action, result.executed, result.reason, decision.proposed, decision.plan,
                       timings)
        )
        state, image, success = result.state, result.image, result.success
        history.append(decision.action)
        if success or decision.action == DONE:
            break
    record.success = success
    record.status = "completed"
    record.wall_s = time.perf_counter() - started
    return record
