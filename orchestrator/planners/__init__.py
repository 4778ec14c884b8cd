"""Planners, registered by name: the name is the episode ``mode``."""

from .base import PLANNERS, Observation, Planner, PlannerDecision, create_planner, register
from . import baselines  # noqa: F401  (registers expert and random)

__all__ = ["PLANNERS", "Observation", "Planner", "PlannerDecision", "create_planner", "register"]
