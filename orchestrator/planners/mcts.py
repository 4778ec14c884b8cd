"""MCTS with the VLM as the proposal policy and the expert as the value (the paper's
appendix "MCTS", after AlphaGo Zero).

Edges hold N(s,a), W(s,a) and Q = W/N. Select: from the root, follow the edge with
the largest Q + c_explore * sqrt(sum_a' N(s,a')) / (1 + N(s,a)); a node without
edges first gets the VLM's top-5 actions. Expand: step the simulator along the
chosen edge; the new state's value is V = exp(-lambda * S), S the number of steps
the expert takes from it to the goal. Backup: N += 1, W += V along the path. After
the iterations, execute the root action with the highest Q; replan every step.

:class:`SearchTree` is the bookkeeping alone (no I/O), tested on its own.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

from services.common.schemas import ImagePayload

from ..clients import PolicyClient, SimClient
from .base import Observation, Planner, PlannerDecision, register
from .vlm import Timer, propose_request

VALUE_IMAGE_SIZE = (16, 16)  # expert value rollouts need no picture; the smallest the simulator renders


@dataclass
class Edge:
    action: str
    n: int = 0
    w: float = 0.0
    child: Node | None = None

    @property
    def q(self) -> float:
        return self.w / self.n if self.n else 0.0


@dataclass
class Node:
    state: str
    image: ImagePayload
    history: list[str]
    success: bool = False
    edges: list[Edge] | None = None  # None until the VLM has proposed here


@dataclass
class SearchTree:
    c_explore: float = 0.5
    root: Node | None = None
    iterations: int = 0
    expansions: int = 0
    depths: list[int] = field(default_factory=list)

    def select(self, node: Node) -> Edge:
        """The edge with the largest Q + U; ties go to the VLM's earlier (likelier) candidate."""
        assert node.edges, "select needs a node with edges"
        total = sum(edge.n for edge in node.edges)
        root_total = math.sqrt(total)
        return max(node.edges, key=lambda e: e.q + self.c_explore * root_total / (1 + e.n))

    @staticmethod
    def backup(path: list[Edge], value: float) -> None:
        for edge in path:
            edge.n += 1
            edge.w += value

    def best_action(self) -> str:
        assert self.root is not None and self.root.edges, "search the tree before asking for its best action"
        visited = [e for e in self.root.edges if e.n] or self.root.edges
        return max(visited, key=lambda e: e.q).action


@register("mcts")
class MctsPlanner(Planner):
    needs = frozenset({"policy", "sim"})

    def __init__(
        self,
        policy: PolicyClient,
        sim: SimClient,
        iterations: int = 50,
        c_explore: float = 0.5,
        top_k: int = 5,
        value_lambda: float = 0.1,
        value_horizon: int = 50,
        value: str = "expert",
        **_: Any,
    ):
        if value not in VALUES:
            raise ValueError(f"unknown MCTS value {value!r}; registered: {', '.join(sorted(VALUES))}")
        self.steps_to_goal = VALUES[value]
        self.policy = policy
        self.sim = sim
        self.iterations = iterations
        self.c_explore = c_explore
        self.top_k = top_k
        self.value_lambda = value_lambda
        self.value_horizon = value_horizon

    def act(self, obs: Observation) -> PlannerDecision:
        timer = Timer()
        versions: dict[str, str] = {}
        tree = SearchTree(self.c_explore, Node(obs.state, obs.image, list(obs.history)))
        for _ in range(self.iterations):
            node, path = tree.root, []
            while True:
                if node.success:
                    value = 1.0
                    break
                if node.edges is None:
                    started = time.perf_counter()
                    answer = self.policy.propose(propose_request(obs, node.image, node.history[-10:],
                                                                 top_k=self.top_k))
                    timer.add("vlm", started)
                    versions["vlm"] = answer.model_version
                    node.edges = _unique_edges(answer)
                edge = tree.select(node)
                path.append(edge)
                if edge.child is None:
                    started = time.perf_counter()
                    result = self.sim.step(obs.task, node.state, edge.action)
                    edge.child = Node(result.state, result.image, node.history + [edge.action], result.success)
                    value = self.value(obs, edge.child)
                    timer.add("search", started)
                    tree.expansions += 1
                    break
                node = edge.child
            tree.backup(path, value)
            tree.iterations += 1
            tree.depths.append(len(path))
        return PlannerDecision(action=tree.best_action(), timings=timer.seconds, model_versions=versions)

    def value(self, obs: Observation, node: Node) -> float:
        """exp(-lambda * S), S = expert steps from the node's state to the goal (the
        horizon when the expert does not get there)."""
        steps = 0 if node.success else self.steps_to_goal(self.sim, obs, node.state, self.value_horizon)
        return math.exp(-self.value_lambda * min(steps, self.value_horizon))


def expert_steps(sim: SimClient, obs: Observation, state: str, horizon: int) -> int:
    """The simulator's count (abstract rollout of the expert over the piece facts)."""
    steps = sim.expert(obs.task, state).steps_to_goal
    return horizon if steps is None else steps


def rollout_steps(sim: SimClient, obs: Observation, state: str, horizon: int) -> int:
    """Step the expert through the simulator until the goal (the paper's estimate)."""
    success, steps = False, 0
    while not success and steps < horizon:
        result = sim.step(obs.task, state, sim.expert(obs.task, state).action, VALUE_IMAGE_SIZE)
        state, success, steps = result.state, result.success, steps + 1
    return steps


VALUES = {"expert": expert_steps, "rollout": rollout_steps}


def _unique_edges(answer) -> list[Edge]:
    """The VLM's candidates in its order, duplicates removed."""
    return [Edge(action) for action in dict.fromkeys(c.action for c in answer.candidates)]
