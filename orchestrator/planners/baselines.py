"""Baselines that need no model: the privileged expert and a uniform random policy."""

from __future__ import annotations

import random
import time

from services.common.actions import legal_actions

from ..clients import SimClient
from .base import Observation, Planner, PlannerDecision, register


@register("expert")
class ExpertPlanner(Planner):
    """The oracle (Algorithm 3) through the simulator's /v1/expert: full state."""

    needs = frozenset({"sim"})

    def __init__(self, sim: SimClient, **_: object):
        self.sim = sim

    def act(self, obs: Observation) -> PlannerDecision:
        started = time.perf_counter()
        decision = self.sim.expert(obs.task, obs.state)
        return PlannerDecision(action=decision.action, timings={"policy": time.perf_counter() - started})


@register("random")
class RandomPlanner(Planner):
    """Uniform over the legal actions for the board's colours; seeded per episode."""

    def __init__(self, seed: int = 0, **_: object):
        self.seed = seed
        self._rng = random.Random(seed)

    def act(self, obs: Observation) -> PlannerDecision:
        if obs.step == 0:  # same episode, same choices, whatever ran before
            self._rng = random.Random(f"{self.seed}:{obs.task.seed}:{obs.init_seed}")
        return PlannerDecision(action=self._rng.choice(legal_actions(obs.colors)))
