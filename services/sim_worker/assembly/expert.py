"""Piece and task statuses and the oracle expert (paper appendix C, Algorithm 3).

Pure logic over per-piece facts and the dependency graph; no MuJoCo here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

from services.common.actions import COLORS, DONE

PIECE_STATUSES = ("DONE", "READY", "BAD_B", "BAD_D", "BLOCKED_P", "BLOCKED_S")
TASK_STATUSES = ("DONE", "READY", "BAD_B")


class Facts(Protocol):
    at_goal: bool
    upright: bool
    held: bool
    misplaced: bool


@dataclass(frozen=True)
class ExpertDecision:
    action: str
    acceptable: list[str]  # every action Algorithm 3 allows here, in canonical colour order
    piece_status: dict[str, str]
    task_status: str


def piece_statuses(
    facts: Sequence[Facts], predecessors: Sequence[frozenset[int]], successors: Sequence[frozenset[int]]
) -> list[str]:
    """DONE: at its goal with every predecessor DONE. BAD_B: at its goal while a
    predecessor is missing (it blocks that predecessor), or stuck in the board off its
    goal. Every other piece is BLOCKED_P (a predecessor is not DONE), BLOCKED_S (a
    successor sits in the board above it), BAD_D (lying on its side) or READY."""
    done: dict[int, bool] = {}

    def is_done(i: int) -> bool:
        if i not in done:
            done[i] = facts[i].at_goal and all(is_done(p) for p in predecessors[i])
        return done[i]

    statuses = []
    for i, f in enumerate(facts):
        if is_done(i):
            statuses.append("DONE")
        elif f.at_goal or f.misplaced:
            statuses.append("BAD_B")
        elif not all(is_done(p) for p in predecessors[i]):
            statuses.append("BLOCKED_P")
        elif any(facts[s].at_goal for s in successors[i]):
            statuses.append("BLOCKED_S")
        elif not f.upright:
            statuses.append("BAD_D")
        else:
            statuses.append("READY")
    return statuses


def task_status(statuses: Sequence[str]) -> str:
    if all(s == "DONE" for s in statuses):
        return "DONE"
    if any(s in ("READY", "BAD_D") for s in statuses):
        return "READY"
    return "BAD_B"


def canonical_order(colors: Sequence[str]) -> list[str]:
    """Colours in the palette order the prompt shows: the expert's tie-break rule."""
    return sorted(colors, key=COLORS.index)


def decide(
    colors: Sequence[str],
    facts: Sequence[Facts],
    predecessors: Sequence[frozenset[int]],
    successors: Sequence[frozenset[int]],
    held: int | None,
) -> ExpertDecision:
    statuses = piece_statuses(facts, predecessors, successors)
    overall = task_status(statuses)
    by_color = dict(zip(colors, statuses, strict=True))
    if held is not None:
        color = colors[held]
        status = statuses[held]
        if status == "BAD_D":
            action = f"reorient {color}"
        elif status == "READY":
            action = f"insert {color}"
        else:  # BLOCKED_P or BLOCKED_S: it cannot go in yet
            action = f"put down {color}"
        return ExpertDecision(action, [action], by_color, overall)
    if overall == "DONE":
        return ExpertDecision(DONE, [DONE], by_color, overall)
    if overall == "READY" and not any(f.misplaced for f in facts):
        candidates = [i for i, s in enumerate(statuses) if s in ("READY", "BAD_D")]
    else:
        # Remove a blocking piece that nothing else in the board rests on.
        candidates = [
            i
            for i, s in enumerate(statuses)
            if s == "BAD_B" and (facts[i].misplaced or not any(facts[j].at_goal for j in successors[i]))
        ]
    acceptable = [f"pick up {c}" for c in canonical_order([colors[i] for i in candidates])]
    return ExpertDecision(acceptable[0], acceptable, by_color, overall)


@dataclass
class _AbstractFacts:
    at_goal: bool
    upright: bool
    held: bool
    misplaced: bool


def steps_to_goal(
    colors: Sequence[str],
    facts: Sequence[Facts],
    predecessors: Sequence[frozenset[int]],
    successors: Sequence[frozenset[int]],
    held: int | None,
    limit: int = 50,
) -> int | None:
    """How many steps Algorithm 3 takes from here until every piece is DONE, when
    every primitive does what it is meant to: an abstract rollout over the facts, no
    physics (``tests/sim_worker/test_expert.py`` checks it against rollouts in the
    simulator). ``None`` when it would take more than ``limit`` steps."""
    state = [_AbstractFacts(f.at_goal, f.upright, f.held, f.misplaced) for f in facts]
    for steps in range(limit + 1):
        decision = decide(colors, state, predecessors, successors, held)
        if decision.task_status == "DONE":
            return steps
        verb, _, color = decision.action.rpartition(" ")
        i = list(colors).index(color)
        piece = state[i]
        if verb == "pick up":
            piece.held, piece.at_goal, piece.misplaced, held = True, False, False, i
        elif verb == "put down":
            piece.held, held = False, None
        elif verb == "reorient":
            piece.upright = True
        elif verb == "insert":
            piece.held, piece.at_goal, held = False, True, None
        else:  # pragma: no cover - decide() only emits the four verbs while not DONE
            raise AssertionError(f"unexpected expert action {decision.action!r}")
    return None
