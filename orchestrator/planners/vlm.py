"""Planners that ask the VLM: ``propose`` (no reflection at test time) and the
reflective planner of the paper's Algorithm 2, whose imagination is pluggable:
``reflect-sim`` imagines with the simulator (a fork of the current state);
``reflect-diffusion`` (the dynamics issue) registers one that imagines with the
diffusion dynamics model.

Algorithm 2: starting from the current image, propose an action on each imagined
image and imagine the image after it, H times; then reflect on the last imagined
image with the plan, and execute the reflected action.
"""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from collections.abc import Collection
from dataclasses import dataclass, field
from typing import Any

from services.common.actions import DONE
from services.common.plan_choice import choose, plan_choice
from services.common.schemas import (  # the paper's H, the API's bounds and the avoid-refused help: the wire's
    AVOID_REFUSED_HELP,  # noqa: F401 - re-exported
    DEFAULT_HORIZON,
    MAX_REFLECT_ROUNDS,  # noqa: F401 - re-exported
    ImagePayload,
    PerceiveRequest,
    PerceiveResponse,
    PolicyResponse,
    ProposeRequest,
    ReflectRequest,
)

from ..clients import PerceptionClient, PolicyClient, SimClient
from .base import Observation, Planner, PlannerDecision, frame_digest, refused_after, register

DEFAULT_REFLECT_ROUNDS = 1  # the paper reflects once per step


def propose_request(obs: Observation, image: ImagePayload, history: list[str], top_k: int | None = None
                    ) -> ProposeRequest:
    return ProposeRequest(goal_image=obs.goal_image, image=image, history=history, colors=obs.colors, top_k=top_k)


def best_unrefused(answer: PolicyResponse, refused: Collection[str]) -> str:
    """The policy's best action that the simulator has not refused at this state: asking
    again for a refused action leaves the state as it is, so a deterministic policy would
    ask for it to the step limit. The answer's own action when nothing was refused, or
    when every candidate was."""
    if answer.action not in refused:
        return answer.action
    return next((c.action for c in answer.candidates if c.action not in refused), answer.action)


TOP_CANDIDATES = 3  # candidates a step record keeps, with their chances


def top_candidates(answer: PolicyResponse, k: int = TOP_CANDIDATES) -> list[dict]:
    """The answer's ``k`` best actions with their chances among the answer's candidates
    (every legal action unless the request asked for ``top_k``), rounded for the record."""
    if not answer.candidates:
        return []
    best = max(c.logprob for c in answer.candidates)
    total = sum(math.exp(c.logprob - best) for c in answer.candidates)
    return [{"action": c.action, "prob": round(math.exp(c.logprob - best) / total, 4)}
            for c in answer.candidates[:k]]


def ranked_firsts(answer: PolicyResponse, refused: Collection[str], k: int) -> list[str]:
    """The proposal's k best actions not refused at this state, best first (the first is
    what ``propose --avoid-refused`` executes)."""
    ranked = [best_unrefused(answer, refused)]
    ranked += [c.action for c in answer.candidates if c.action not in refused and c.action not in ranked]
    return ranked[:k]


class Timer:
    """Seconds by component, accumulated over one decision."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}

    def add(self, component: str, started: float) -> None:
        self.seconds[component] = self.seconds.get(component, 0.0) + time.perf_counter() - started


@register("propose")
class ProposePlanner(Planner):
    """The VLM's proposal, executed as is (with ``avoid_refused``, its best action not
    refused at this state)."""

    needs = frozenset({"policy"})

    def __init__(self, policy: PolicyClient, avoid_refused: bool = False, **_: Any):
        self.policy = policy
        self.avoid_refused = avoid_refused

    def propose(self, obs: Observation) -> tuple[PolicyResponse, str]:
        """The policy's answer at ``obs`` and the action taken from it."""
        answer = self.policy.propose(propose_request(obs, obs.image, obs.history))
        return answer, best_unrefused(answer, obs.refused) if self.avoid_refused else answer.action

    def act(self, obs: Observation) -> PlannerDecision:
        started = time.perf_counter()
        answer, action = self.propose(obs)
        return PlannerDecision(action=action, timings={"vlm": time.perf_counter() - started},
                               model_versions={"vlm": answer.model_version}, candidates=top_candidates(answer))


@dataclass
class Imagined:
    """Where the imagination stands after some imagined actions."""

    image: ImagePayload
    handle: Any  # what the imagination needs to go on (a simulator state token, or nothing)
    success: bool = False  # the imagination says the goal is reached
    # actions refused at this imagined state since the last executed one (only an
    # imagination that knows, the simulator, says so)
    refused: list[str] = field(default_factory=list)


class Imagination(ABC):
    """Imagines the next image after an action (simulator fork or dynamics model)."""

    component = "imagination"

    @abstractmethod
    def start(self, obs: Observation) -> Imagined: ...

    @abstractmethod
    def advance(self, obs: Observation, now: Imagined, action: str) -> Imagined: ...

    def model_versions(self) -> dict[str, str]:
        return {}


class SimImagination(Imagination):
    """The simulator as a perfect dynamics model: step a fork of the current state."""

    def __init__(self, sim: SimClient):
        self.sim = sim

    def start(self, obs: Observation) -> Imagined:
        return Imagined(obs.image, obs.state, refused=list(obs.refused))

    def advance(self, obs: Observation, now: Imagined, action: str) -> Imagined:
        result = self.sim.step(obs.task, now.handle, action)
        return Imagined(result.image, result.state, result.success,
                        refused_after(now.refused, action, result.executed))


class ReflectivePlanner(Planner):
    """Algorithm 2 over any :class:`Imagination`, with up to ``rounds`` reflections
    per step (beyond the paper, whose reflection is one round): after a revision the
    revised action's plan is imagined and reflected on again, until the reflection
    keeps the plan's first action, answers an action already reflected on, or the
    rounds are spent. The last reflection's action is executed."""

    def __init__(self, policy: PolicyClient, imagination: Imagination, horizon: int = DEFAULT_HORIZON,
                 rounds: int = DEFAULT_REFLECT_ROUNDS, avoid_refused: bool = False):
        if horizon < 1:
            raise ValueError(f"the reflection horizon must be at least 1, got {horizon}")
        if rounds < 1:
            raise ValueError(f"reflection rounds must be at least 1, got {rounds}")
        self.policy = policy
        self.imagination = imagination
        self.horizon = horizon
        self.rounds = rounds
        self.avoid_refused = avoid_refused

    def _choice(self, answer: PolicyResponse, refused: Collection[str]) -> str:
        return best_unrefused(answer, refused) if self.avoid_refused else answer.action

    def act(self, obs: Observation) -> PlannerDecision:
        timer = Timer()
        versions: dict[str, str] = {}
        situation = self.read_situation(obs, timer)
        proposals: list[PolicyResponse] = []
        plan, future = self.imagine_plan(obs, None, timer, versions, proposals)
        proposal = plan[0]
        reflected = {proposal}  # the first actions of every plan judged so far, this plan's included
        reflections = 0
        while True:
            started = time.perf_counter()
            answer = self.reflect(obs, future, plan)
            timer.add("vlm", started)
            reflections += 1
            versions["vlm"] = answer.model_version
            revised = self._choice(answer, obs.refused)
            if revised in reflected or reflections >= self.rounds:  # kept, repeated, or out of rounds
                break
            reflected.add(revised)
            plan, future = self.imagine_plan(obs, revised, timer, versions)
        revised = self.final_action(obs, answer, revised, timer, situation)
        versions.update(self.imagination.model_versions())
        return PlannerDecision(
            action=revised,
            proposed=proposal if revised != proposal else None,
            plan=plan,
            future_image=future,
            timings=timer.seconds,
            model_versions=versions,
            reflections=reflections,
            situation=situation,
            candidates=top_candidates(proposals[0]) if proposals else [],
            reflection_candidates=top_candidates(answer),
        )

    def read_situation(self, obs: Observation, timer: Timer) -> str | None:
        """The current state as this planner reads it (a key the episode pairs with the
        executed action in ``Observation.tried``); none by default."""
        return None

    def final_action(self, obs: Observation, answer: PolicyResponse, reflected: str, timer: Timer,
                     situation: str | None = None) -> str:
        """The action executed, given the last reflection's ``answer`` and its choice
        ``reflected`` (a variant may look further)."""
        return reflected

    def imagine_plan(self, obs: Observation, first: str | None, timer: Timer, versions: dict[str, str],
                     proposals: list[PolicyResponse] | None = None) -> tuple[list[str], ImagePayload]:
        """Up to H actions from the current image, each proposed on the image the last
        one leads to (``first``, when given, is the plan's first action instead of a
        proposal), and the image at the plan's end. Each proposal's answer is appended to
        ``proposals`` when given."""
        started = time.perf_counter()
        now = self.imagination.start(obs)
        timer.add(self.imagination.component, started)
        plan: list[str] = []
        for _ in range(self.horizon):
            if first is not None and not plan:
                action = first
            else:
                started = time.perf_counter()
                answer = self.policy.propose(propose_request(obs, now.image, obs.history + plan))
                timer.add("vlm", started)
                versions["vlm"] = answer.model_version
                if proposals is not None:
                    proposals.append(answer)
                action = self._choice(answer, now.refused)
            plan.append(action)
            if action == DONE:
                break
            started = time.perf_counter()
            now = self.imagination.advance(obs, now, action)
            timer.add(self.imagination.component, started)
            if now.success:
                break
        return plan, now.image

    def reflect(self, obs: Observation, future: ImagePayload, plan: list[str]) -> PolicyResponse:
        return self.policy.reflect(ReflectRequest(goal_image=obs.goal_image, image=obs.image, future_image=future,
                                                  history=obs.history, plan=plan, colors=obs.colors))


@register("reflect-sim")
class ReflectSimPlanner(ReflectivePlanner):
    """Reflection on the future the simulator shows for the VLM's own plan."""

    needs = frozenset({"policy", "sim"})

    def __init__(self, policy: PolicyClient, sim: SimClient, horizon: int = DEFAULT_HORIZON,
                 reflect_rounds: int = DEFAULT_REFLECT_ROUNDS, avoid_refused: bool = False, **_: Any):
        super().__init__(policy, SimImagination(sim), horizon, reflect_rounds, avoid_refused)


@register("reflect-sim-unvisited")
class ReflectSimUnvisitedPlanner(ReflectSimPlanner):
    """``reflect-sim`` that never steps back into a state the episode has already been in
    (beyond the paper): where the reflected action leads, on a simulator fork, to a frame
    seen before in this episode, the reflection's next best action that leads somewhere
    new is taken instead (the reflected one where every candidate goes back). In a
    deterministic world a shortest plan never revisits a state, and the closed loop's
    failures are cycles back to exact earlier frames (docs/vlm.md). A refused action
    leaves the frame as it is, so this also never repeats one. Costs a simulator step
    per candidate tried."""

    def final_action(self, obs: Observation, answer: PolicyResponse, reflected: str, timer: Timer,
                     situation: str | None = None) -> str:
        return first_unvisited(self.imagination, obs, answer, reflected, self.avoid_refused, timer,
                               tried_here(obs, situation))


def first_unvisited(imagination: Imagination, obs: Observation, answer: PolicyResponse, chosen: str,
                    avoid_refused: bool, timer: Timer, tried: Collection[str] = ()) -> str:
    """``chosen`` unless it leads (on the imagination, a simulator fork) to a frame the
    episode has shown, or is one of ``tried`` (actions not to repeat here); then the
    answer's next best action that is neither; ``chosen`` where every candidate is one or
    the other. ``done`` is never put in its place."""
    if (not obs.visited and not tried) or chosen == DONE:
        return chosen
    skip = {chosen, DONE, *(obs.refused if avoid_refused else ())}
    start = imagination.start(obs)
    for action in [chosen] + [c.action for c in answer.candidates if c.action not in skip]:
        if action in tried:
            continue
        started = time.perf_counter()
        then = imagination.advance(obs, start, action)
        timer.add(imagination.component, started)
        if then.success or frame_digest(then.image) not in obs.visited:
            return action
    return chosen


@register("propose-unvisited")
class ProposeUnvisitedPlanner(ProposePlanner):
    """``propose`` with ``reflect-sim-unvisited``'s guard and nothing else (beyond the
    paper): the proposal, unless a simulator fork shows it leads back to a frame of this
    episode, then the proposal's next best action that leads somewhere new. The baseline
    that tells the guard's share of ``reflect-sim-unvisited`` from the reflection's."""

    needs = frozenset({"policy", "sim"})

    def __init__(self, policy: PolicyClient, sim: SimClient, avoid_refused: bool = False, **_: Any):
        super().__init__(policy, avoid_refused)
        self.imagination = SimImagination(sim)

    def act(self, obs: Observation) -> PlannerDecision:
        timer = Timer()
        situation = self.read_situation(obs, timer)
        started = time.perf_counter()
        answer, proposal = self.propose(obs)
        timer.add("vlm", started)
        action = first_unvisited(self.imagination, obs, answer, proposal, self.avoid_refused, timer,
                                 tried_here(obs, situation))
        return PlannerDecision(action=action, proposed=proposal if action != proposal else None,
                               timings=timer.seconds, model_versions={"vlm": answer.model_version},
                               situation=situation, candidates=top_candidates(answer))

    def read_situation(self, obs: Observation, timer: Timer) -> str | None:
        return None


SITUATION_FACTS = ("at_goal", "held", "upright", "misplaced")


def situation_key(reading: PerceiveResponse) -> str:
    """A state as the VLM's tower reads it, where it does not matter where on the table
    a piece lies: per colour, whether it shows and which of SITUATION_FACTS hold (chance
    above one half), e.g. ``blue:1100,red:10000``."""
    return ",".join(f"{color}:{int(r.present > 0.5)}" + "".join(str(int(getattr(r, f) > 0.5)) for f in SITUATION_FACTS)
                    for color, r in sorted(reading.readings.items()))


def tried_here(obs: Observation, situation: str | None) -> set[str]:
    """The actions this episode has executed from ``situation`` before."""
    return {action for seen, action in obs.tried if seen == situation} if situation is not None else set()


class SituationReading:
    """Reads the situation of each step through the VLM's ``/v1/perceive`` (for the
    ``-untried`` planners)."""

    def __init__(self, policy: PolicyClient, **kwargs: Any) -> None:
        if not callable(getattr(policy, "perceive", None)):
            raise ValueError(f"mode {self.mode!r} reads situations through the VLM's perceive "
                             f"(/v1/perceive); {type(policy).__name__} has none")
        super().__init__(policy=policy, **kwargs)
        self.perception: PerceptionClient = policy

    def read_situation(self, obs: Observation, timer: Timer) -> str | None:
        started = time.perf_counter()
        reading = self.perception.perceive(PerceiveRequest(image=obs.image, colors=obs.colors))
        timer.add("vlm", started)
        return situation_key(reading)


@register("propose-untried")
class ProposeUntriedPlanner(SituationReading, ProposeUnvisitedPlanner):
    """``propose-unvisited`` that also never repeats an action from a situation it was
    taken in before (beyond the paper). The situation is what the VLM's tower reads
    (which piece is in its place, held, upright, misplaced), not the pixels: a piece put
    down elsewhere on the table is a new frame of the same situation, and the closed
    loop's failures wander through such frames (pick up X, insert X stopped above the
    goal, put down X, pick up X again). A shortest plan never takes the same action from
    the same situation twice; a failed insert leaves the situation as it was, so the
    action after it must differ too. Costs one ``/v1/perceive`` a step."""


@register("reflect-sim-untried")
class ReflectSimUntriedPlanner(SituationReading, ReflectSimUnvisitedPlanner):
    """``reflect-sim-unvisited`` with ``propose-untried``'s second guard: the reflected
    action, unless the episode already took it from this situation (as the VLM reads it)
    or it leads back to a frame seen before; then the reflection's next best action that
    does neither."""


DEFAULT_PLANS = 3  # first actions whose plans are imagined and reflected on, per step
DEFAULT_PLAN_CHOICE = "sum"


class PlanComparingPlanner(ReflectivePlanner):
    """Reflection on the plans of the K best first actions rather than the proposal's
    alone (beyond the paper): each plan is imagined from its first action and reflected
    on, and a rule of :mod:`services.common.plan_choice` takes one action from the K
    answers. Where the proposal's future looks plausible the one-plan reflection keeps a
    wrong proposal; here its answer stands beside the answers on the other plans'
    futures. Costs about K times a reflect step."""

    def __init__(self, policy: PolicyClient, imagination: Imagination, horizon: int = DEFAULT_HORIZON,
                 plans: int = DEFAULT_PLANS, rule: str = DEFAULT_PLAN_CHOICE, avoid_refused: bool = False):
        super().__init__(policy, imagination, horizon, avoid_refused=avoid_refused)
        if plans < 1:
            raise ValueError(f"plans to compare must be at least 1, got {plans}")
        plan_choice(rule)  # an unknown rule fails here, not at the first step
        self.plans = plans
        self.rule = rule

    def act(self, obs: Observation) -> PlannerDecision:
        timer = Timer()
        started = time.perf_counter()
        answer = self.policy.propose(propose_request(obs, obs.image, obs.history))
        timer.add("vlm", started)
        versions = {"vlm": answer.model_version}
        refused = obs.refused if self.avoid_refused else ()
        firsts = ranked_firsts(answer, refused, self.plans)
        judged, imagined = [], {}
        for first in firsts:
            plan, future = self.imagine_plan(obs, first, timer, versions)
            started = time.perf_counter()
            reflection = self.reflect(obs, future, plan)
            timer.add("vlm", started)
            scores = {c.action: c.logprob for c in reflection.candidates}
            judged.append((first, {a: v for a, v in scores.items() if a not in refused} or scores))
            imagined[first] = (plan, future)
        action = choose(self.rule, judged)
        plan, future = imagined.get(action, imagined[firsts[0]])
        versions.update(self.imagination.model_versions())
        return PlannerDecision(action=action, proposed=firsts[0] if action != firsts[0] else None, plan=plan,
                               future_image=future, timings=timer.seconds, model_versions=versions,
                               reflections=len(judged), candidates=top_candidates(answer))


class SimPlansPlanner(PlanComparingPlanner):
    """Reflection with the simulator on the K best first actions' plans, one action
    chosen from the K reflections by the variant's ``rule`` (:class:`PlanComparingPlanner`)."""

    needs = frozenset({"policy", "sim"})
    rule = DEFAULT_PLAN_CHOICE

    def __init__(self, policy: PolicyClient, sim: SimClient, horizon: int = DEFAULT_HORIZON,
                 avoid_refused: bool = False, **_: Any):
        super().__init__(policy, SimImagination(sim), horizon, rule=self.rule, avoid_refused=avoid_refused)


@register("reflect-sim-plans")
class ReflectSimPlansPlanner(SimPlansPlanner):
    """The action the K plans' reflections agree on most (plan_choice ``sum``)."""

    rule = "sum"


@register("reflect-sim-kept")
class ReflectSimKeptPlanner(SimPlansPlanner):
    """The best-ranked first action whose own plan's reflection keeps it, else the
    proposal's reflection (plan_choice ``kept``): the paper's reflection where it keeps
    the proposal, the next plan it would keep where it does not."""

    rule = "kept"
