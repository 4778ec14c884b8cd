"""The planner interface and its registry."""

from __future__ import annotations

import hashlib
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from services.common.schemas import ImagePayload, TaskSpec


@dataclass
class Observation:
    """What a planner sees at one step. ``state`` is the simulator token: only
    privileged planners (the expert) and simulator imagination may use it."""

    task: TaskSpec
    init_seed: int
    state: str
    goal_image: ImagePayload
    image: ImagePayload
    history: list[str]
    colors: list[str]
    step: int
    # actions the simulator refused (did not execute) at this very state, since the last
    # one it executed: asking for them again changes nothing
    refused: list[str] = field(default_factory=list)
    # frame_digest of every frame of this episode so far, the current one included
    visited: list[str] = field(default_factory=list)
    # (situation, action) of every executed step so far, the situation as the planner
    # read the state it acted in (PlannerDecision.situation; planners that read none add none)
    tried: list[tuple[str, str]] = field(default_factory=list)


def frame_digest(image: ImagePayload) -> str:
    """A short digest of a frame's encoding: the simulator renders the same state to the
    same pixels and the codec encodes them to the same bytes, so equal digests are the
    same state seen again."""
    return hashlib.sha256(image.data.encode()).hexdigest()[:16]


def refused_after(refused: list[str], action: str, executed: bool) -> list[str]:
    """The refused actions at the state after ``action``: none once one executed (the
    state changed), else ``refused`` with ``action`` added."""
    if executed:
        return []
    return refused if action in refused else [*refused, action]


@dataclass
class PlannerDecision:
    action: str
    proposed: str | None = None  # the first proposal, when reflection revised it
    plan: list[str] = field(default_factory=list)
    future_image: ImagePayload | None = None
    timings: dict[str, float] = field(default_factory=dict)  # seconds by component
    model_versions: dict[str, str] = field(default_factory=dict)
    invalid: str | None = None  # the planner produced no legal action (e.g. an unparsable answer): why
    reflections: int = 0  # reflect calls made for this decision
    situation: str | None = None  # the current state as the planner read it (a key), when it reads one
    # the proposal's best actions with their chances, best first ({"action", "prob"}), and
    # the last reflection's, for whoever looks at the step (the episode viewer)
    candidates: list[dict] = field(default_factory=list)
    reflection_candidates: list[dict] = field(default_factory=list)


class Planner(ABC):
    mode: str = ""
    needs: frozenset[str] = frozenset()  # the services it calls: "sim", "policy", "dynamics", "zero_shot"

    @abstractmethod
    def act(self, obs: Observation) -> PlannerDecision: ...


PLANNERS: dict[str, type[Planner]] = {}


def register(name: str) -> Callable[[type[Planner]], type[Planner]]:
    def wrap(cls: type[Planner]) -> type[Planner]:
        cls.mode = name
        PLANNERS[name] = cls
        return cls

    return wrap


def create_planner(mode: str, **deps: Any) -> Planner:
    """Build the planner registered as ``mode`` from the role clients it needs."""
    cls = PLANNERS.get(mode)
    if cls is None:
        raise ValueError(f"unknown mode {mode!r}; registered modes: {', '.join(sorted(PLANNERS))}")
    return cls(**deps)


def check_modes(modes: Sequence[str], what: str = "mode") -> list[str]:
    """``modes`` as a list when every one is registered; else a ValueError that names the
    unknown ones and the registered ones. The one mode check of the CLI, DAgger and the API."""
    unknown = [m for m in modes if m not in PLANNERS]
    if unknown:
        raise ValueError(f"unknown {what}(s) {unknown}; registered modes: {', '.join(sorted(PLANNERS))}")
    return list(modes)


def parse_modes(values: Iterable[str], what: str = "mode") -> list[str]:
    """Modes given repeated and comma-separated (``--mode propose,reflect-sim --mode expert``), checked."""
    return check_modes([m.strip() for v in values for m in v.split(",") if m.strip()], what)
