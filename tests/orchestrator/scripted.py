"""Scripted roles for orchestrator tests: a policy whose answers are chosen by the test
(what planners do with answers is under test, not the model), and a slow simulator."""

from __future__ import annotations

import time

from services.common.actions import legal_actions
from services.common.schemas import (
    ActionCandidate,
    PerceiveRequest,
    PerceiveResponse,
    PieceReading,
    PolicyResponse,
    ProposeRequest,
    ReflectRequest,
)


class ScriptedPolicy:
    """Proposes ``choose(request)`` first, then every other legal action; reflects
    with ``revise(request)`` (default: keep the plan's first action)."""

    def __init__(self, choose, revise=None):
        self.choose, self.revise = choose, revise
        self.proposals: list[ProposeRequest] = []
        self.reflections: list[ReflectRequest] = []

    def _answer(self, best: str, colors: list[str], top_k: int | None) -> PolicyResponse:
        ranked = [best] + [a for a in legal_actions(colors) if a != best]
        ranked = ranked[:top_k] if top_k else ranked
        return PolicyResponse(action=best, model_version="scripted",
                              candidates=[ActionCandidate(action=a, logprob=-float(i)) for i, a in enumerate(ranked)],
                              latency_ms=0.0)

    def propose(self, request: ProposeRequest) -> PolicyResponse:
        self.proposals.append(request)
        return self._answer(self.choose(request), request.colors, request.top_k)

    def reflect(self, request: ReflectRequest) -> PolicyResponse:
        self.reflections.append(request)
        best = self.revise(request) if self.revise else request.plan[0]
        return self._answer(best, request.colors, request.top_k)


class SlowSim:
    """The real simulator, every step ``delay`` seconds longer: a slow replica, and
    episodes long enough to be cut."""

    def __init__(self, sim, delay: float) -> None:
        self.sim, self.delay = sim, delay

    def __getattr__(self, name):
        return getattr(self.sim, name)

    def step(self, *args, **kwargs):
        time.sleep(self.delay)
        return self.sim.step(*args, **kwargs)


class PerceivingPolicy(ScriptedPolicy):
    """A :class:`ScriptedPolicy` that also perceives: each frame is read as the
    simulator's truth about the state behind it (``remember(state, image)`` first)."""

    def __init__(self, sim, task, choose, revise=None):
        super().__init__(choose, revise)
        self.sim, self.task = sim, task
        self.states: dict[str, str] = {}
        self.perceived: list[PerceiveRequest] = []

    def remember(self, state: str, image) -> None:
        self.states[image.data] = state

    def perceive(self, request: PerceiveRequest) -> PerceiveResponse:
        self.perceived.append(request)
        facts = self.sim.expert(self.task, self.states[request.image.data]).piece_facts
        readings = {c: PieceReading(present=1.0, **{k: float(v) for k, v in facts[c].model_dump().items()})
                    for c in request.colors}
        return PerceiveResponse(readings=readings, model_version="scripted", latency_ms=0.0)
