"""Planners, registered by name: the name is the episode ``mode``."""

from . import baselines, diffusion, mcts, vlm, zero_shot  # noqa: F401  (register their planners)
from .base import PLANNERS, Observation, Planner, PlannerDecision, check_modes, create_planner, parse_modes, register

__all__ = ["PLANNERS", "Observation", "Planner", "PlannerDecision", "check_modes", "create_planner", "parse_modes",
           "register"]
