"""Planners, registered by name: the name is the episode ``mode``."""

from .base import PLANNERS, Observation, Planner, PlannerDecision, create_planner, register
from . import baselines, diffusion, mcts, vlm, zero_shot  # noqa: F401  (register their planners)

__all__ = ["PLANNERS", "Observation", "Planner", "PlannerDecision", "create_planner", "register"]
