"""The paper's prompt templates (appendix "Prompts"), owned by the VLM server:
clients send structured fields (history, plan, colours), never prompt text."""

from __future__ import annotations

import re
from collections.abc import Sequence

from services.common.actions import sort_colors

IMAGE_TOKEN = "<image>"
HISTORY_LENGTH = 10  # the last 10 executed actions
NO_HISTORY = "none"

_PREAMBLE = (
    "There is a puzzle consisting of a board and several pieces with different colors on the table. "
    "The goal is to assemble the puzzle with the robot arm. In each step, one of the following four actions can "
    "be taken: pick up [obj], put down [obj], reorient [obj], and insert [obj], where [obj] refers to the piece to "
    f"be manipulated. The image of the goal state is: {IMAGE_TOKEN}. The image of the current state is: "
    f"{IMAGE_TOKEN}. The most recently executed actions are: {{history}}. "
)
PROPOSE_TEMPLATE = (
    _PREAMBLE + "What action should be taken next? Note that [obj] should be a color chosen from the following "
    "list: {colors}."
)
REFLECT_TEMPLATE = (
    _PREAMBLE + "The next {horizon} steps planned by the model is {plan}, from which we are going to only execute "
    "the first action. Note that if the full plan was executed sequentially, the future state would be: "
    f"{IMAGE_TOKEN}. What action should be taken for the immediate next step? Note that [obj] should be a color "
    "chosen from the following list: {colors}. You can modify the initial plan if it leads to an undesired future "
    "state."
)
_PLAN_IN_REFLECT_PROMPT = re.compile(r"planned by the model is (.+?), from which we are going")  # REFLECT_TEMPLATE
NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten")
PROPOSE_IMAGES = ("goal", "current")
REFLECT_IMAGES = ("goal", "current", "future")


def format_history(history: Sequence[str]) -> str:
    recent = list(history)[-HISTORY_LENGTH:]
    return ", ".join(recent) if recent else NO_HISTORY


def format_colors(colors: Sequence[str]) -> str:
    """The colour list in the palette order (the expert's tie-break order)."""
    return ", ".join(sort_colors(colors))


def format_plan(plan: Sequence[str]) -> str:
    return ", ".join(plan) if plan else NO_HISTORY


def plan_in_prompt(prompt: str) -> list[str]:
    """The plan a :func:`reflect_prompt` carries (the inverse of :func:`format_plan`); [] for any other prompt."""
    match = _PLAN_IN_REFLECT_PROMPT.search(prompt)
    if not match or match.group(1) == NO_HISTORY:
        return []
    return [action.strip() for action in match.group(1).split(",")]


def propose_prompt(history: Sequence[str], colors: Sequence[str]) -> str:
    """Images, in order: goal, current."""
    return PROPOSE_TEMPLATE.format(history=format_history(history), colors=format_colors(colors))


def reflect_prompt(history: Sequence[str], plan: Sequence[str], colors: Sequence[str]) -> str:
    """Images, in order: goal, current, future (after the whole plan)."""
    horizon = NUMBER_WORDS[len(plan)] if len(plan) < len(NUMBER_WORDS) else str(len(plan))
    return REFLECT_TEMPLATE.format(
        history=format_history(history), plan=format_plan(plan), colors=format_colors(colors), horizon=horizon
    )
