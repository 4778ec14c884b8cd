"""How one action is chosen from the reflections on several imagined plans of a state.

The paper's reflection (Algorithm 2) judges the one plan imagined from the proposal: where
that plan's future looks plausible it keeps a wrong proposal, having nothing to compare
it with. Imagining the plans of the K best first actions and reflecting on each gives K
answers over the same legal actions; a rule reduces them to one. Pure: the planner that
asks the VLM and ``eval-vlm`` on collected reflection examples use the same rules.

Each judged plan is ``(first action, {action: log-probability})``, the reflection's
scores over the legal actions with that plan's future in view, in the order of the
proposal's ranking (the proposal's own plan first).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Mapping, Sequence

JudgedPlan = tuple[str, Mapping[str, float]]


def normalised(scores: Mapping[str, float]) -> dict[str, float]:
    """Log-probabilities over the scored actions that sum to one (the server's scores are
    of each action's tokens, not normalised over the candidates)."""
    if not scores:
        raise ValueError("expected the reflection's scores over at least one action, got none")
    top = max(scores.values())
    total = top + math.log(sum(math.exp(v - top) for v in scores.values()))
    return {a: v - total for a, v in scores.items()}


def _best(scores: Mapping[str, float]) -> str:
    return max(scores, key=lambda a: scores[a])


def first_plan(judged: Sequence[JudgedPlan]) -> str:
    """The paper's: the reflection on the proposal's plan alone."""
    return _best(judged[0][1])


def _summed_over(judged: Sequence[JudgedPlan], actions: set[str] | None = None) -> str:
    tables = [normalised(scores) for _, scores in judged]
    pool = actions if actions is not None else set().union(*tables)
    return max(sorted(pool), key=lambda a: (sum(t.get(a, -math.inf) for t in tables), tables[0].get(a, -math.inf)))


def summed(judged: Sequence[JudgedPlan]) -> str:
    """The action the K reflections agree on most: log-probabilities summed over the plans
    (an action a reflection did not score counts as impossible there)."""
    return _summed_over(judged)


def self_endorsed(judged: Sequence[JudgedPlan]) -> str:
    """The first action whose own plan's reflection gives it the highest probability: the
    plan whose imagined future best supports starting it."""
    return max(judged, key=lambda plan: normalised(plan[1]).get(plan[0], -math.inf))[0]


def kept_first(judged: Sequence[JudgedPlan]) -> str:
    """The best-ranked first action whose own reflection keeps it; the proposal's
    reflection where none is kept."""
    for first, scores in judged:
        if _best(scores) == first:
            return first
    return first_plan(judged)


def voted(judged: Sequence[JudgedPlan]) -> str:
    """The action most reflections answer; ties go to the summed log-probability."""
    votes = Counter(_best(scores) for _, scores in judged)
    most = max(votes.values())
    return _summed_over(judged, {a for a, n in votes.items() if n == most})


PLAN_CHOICES: dict[str, Callable[[Sequence[JudgedPlan]], str]] = {
    "first": first_plan, "sum": summed, "self": self_endorsed, "kept": kept_first, "vote": voted,
}


def plan_choice(rule: str) -> Callable[[Sequence[JudgedPlan]], str]:
    """The rule named ``rule`` (one of :data:`PLAN_CHOICES`)."""
    if rule not in PLAN_CHOICES:
        raise ValueError(f"unknown plan choice {rule!r}; expected one of {', '.join(PLAN_CHOICES)}")
    return PLAN_CHOICES[rule]


def choose(rule: str, judged: Sequence[JudgedPlan]) -> str:
    """The action ``rule`` (one of :data:`PLAN_CHOICES`) takes from the judged plans."""
    take = plan_choice(rule)
    if not judged:
        raise ValueError("expected at least one judged plan, got none")
    return take(judged)
