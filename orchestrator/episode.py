"""The episode loop: reset, ask the planner, step the simulator, until success,
``done`` or the step limit. Every step records the executed action, the proposal
when reflection revised it, the plan, and the seconds spent by component; the
images (goal, each observation, each imagined future) go to a :class:`FrameSink`
when one is given, for filmstrips."""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Protocol

from services.common.actions import DONE
from services.common.images import payload_to_png_bytes, png_bytes_to_payload
from services.common.schemas import MAX_STEPS, ImagePayload, TaskSpec  # MAX_STEPS: the paper's step limit
from services.vlm_server.prompts import HISTORY_LENGTH

from .clients import SimClient
from .planners.base import Observation, Planner, frame_digest, refused_after


class FrameSink(Protocol):
    """Where an episode's images go. Names: ``goal``, ``obs_000`` (the observation
    before step 0), ``obs_001`` ..., ``future_000`` (the future imagined at step 0)."""

    def put(self, name: str, image: ImagePayload) -> None: ...


class FrameSource(Protocol):
    def get(self, name: str) -> ImagePayload | None: ...


def obs_frame(index: int) -> str:
    return f"obs_{index:03d}"


def future_frame(index: int) -> str:
    return f"future_{index:03d}"


class DirectoryFrames:
    """PNG files in one directory (an evaluation's ``frames/<mode>/<task>_<init>``)."""

    def __init__(self, root: Path):
        self.root = Path(root)

    def put(self, name: str, image: ImagePayload) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        tmp = self.root / f".{name}.png.tmp"
        tmp.write_bytes(payload_to_png_bytes(image))
        tmp.replace(self.root / f"{name}.png")

    def get(self, name: str) -> ImagePayload | None:
        path = self.root / f"{name}.png"
        return png_bytes_to_payload(path.read_bytes()) if path.exists() else None


@dataclass
class StepRecord:
    index: int
    action: str
    executed: bool
    reason: str | None
    proposed: str | None = None  # the first proposal, when reflection changed it
    plan: list[str] = field(default_factory=list)
    timings: dict[str, float] = field(default_factory=dict)
    imagined: bool = False  # a future image was imagined at this step (frame future_NNN)
    reflections: int = 0  # reflect calls at this step (reflect-* modes; more than 1 with reflect_rounds > 1)
    candidates: list[dict] = field(default_factory=list)  # the proposal's best actions, {"action", "prob"}
    reflection_candidates: list[dict] = field(default_factory=list)  # the last reflection's


@dataclass
class EpisodeRecord:
    mode: str
    task: dict
    init_seed: int
    status: str = "running"  # running, completed, failed
    success: bool = False
    steps: list[StepRecord] = field(default_factory=list)
    num_pieces: int = 0
    colors: list[str] = field(default_factory=list)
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
    frames: FrameSink | None = None,
    on_step: callable | None = None,
) -> EpisodeRecord:
    """Run one episode to its end. ``on_step(record)`` is called after every step
    (the API stores progress with it)."""
    record = EpisodeRecord(mode=planner.mode, task=task.model_dump(), init_seed=init_seed)
    started = time.perf_counter()
    sim_started = time.perf_counter()
    reset = sim.reset(task, init_seed, image_size)
    reset_s = time.perf_counter() - sim_started
    record.num_pieces = len(reset.colors)
    record.colors = list(reset.colors)
    if frames is not None:
        frames.put("goal", reset.goal_image)
        frames.put(obs_frame(0), reset.image)
    state, image, history = reset.state, reset.image, []
    refused: list[str] = []  # refused at the current state, since the last executed action
    visited = [frame_digest(reset.image)]  # the frames seen so far (a planner may avoid going back to one)
    tried: list[tuple[str, str]] = []  # (situation as the planner read it, action) of the executed steps
    success = False
    for index in range(max_steps):
        obs = Observation(task, init_seed, state, reset.goal_image, image, history[-HISTORY_LENGTH:],
                          reset.colors, index, list(refused), list(visited), list(tried))
        decision = planner.act(obs)
        record.model_versions.update(decision.model_versions)
        timings = dict(decision.timings)
        if index == 0:
            timings["sim"] = reset_s
        if decision.invalid is not None:  # the step is spent and nothing moves
            step = StepRecord(index, decision.action, False, decision.invalid, decision.proposed, decision.plan,
                              timings)
        else:
            sim_started = time.perf_counter()
            result = sim.step(task, state, decision.action, image_size)
            timings["sim"] = timings.get("sim", 0.0) + time.perf_counter() - sim_started
            step = StepRecord(index, decision.action, result.executed, result.reason, decision.proposed,
                              decision.plan, timings)
            state, image, success = result.state, result.image, result.success
            history.append(decision.action)
            refused = refused_after(refused, decision.action, result.executed)
            if result.executed and decision.situation is not None:
                tried.append((decision.situation, decision.action))
            digest = frame_digest(image)
            if digest not in visited:
                visited.append(digest)
        if frames is not None:
            frames.put(obs_frame(index + 1), image)
            if decision.future_image is not None:
                frames.put(future_frame(index), decision.future_image)
        step.imagined = decision.future_image is not None
        step.reflections = decision.reflections
        step.candidates, step.reflection_candidates = decision.candidates, decision.reflection_candidates
        record.steps.append(step)
        if on_step is not None:
            on_step(record)
        if success or decision.action == DONE:
            break
    record.success = success
    record.status = "completed"
    record.wall_s = time.perf_counter() - started
    return record
