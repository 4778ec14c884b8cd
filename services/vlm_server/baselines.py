"""A policy that sees no image: the yardstick for "does the VLM use its eyes".

It predicts the next action from the executed history and the colour list alone,
by counting on the training boards: colours are replaced by their rank in the
prompt's colour list (boards share no colours otherwise), and the most frequent
expert action after the longest history suffix seen in training wins (backing off
to shorter suffixes, down to "the board has n colours"). It is scored exactly as
the VLM is: right when the action is in the expert's acceptable set.
"""

from __future__ import annotations

import re
from collections import Counter, defaultdict
from collections.abc import Sequence
from pathlib import Path

from services.common.actions import parse_action, sort_colors
from services.sim_worker.assembly.tasksets import HELD_OUT_FROM, is_held_out

from .prompts import HISTORY_LENGTH
from .train import _COLORS_IN_PROMPT, load_examples

_HISTORY_IN_PROMPT = re.compile(r"The most recently executed actions are: (.*?)\. (?:What|The next)")
SUFFIXES = (HISTORY_LENGTH, 6, 4, 3, 2, 1, 0)


def _state(prompt: str) -> tuple[list[str], list[str]]:
    history_text = _HISTORY_IN_PROMPT.search(prompt).group(1)
    history = [] if history_text == "none" else [a.strip() for a in history_text.split(",")]
    colors = sort_colors([c.strip() for c in _COLORS_IN_PROMPT.search(prompt).group(1).split(",")])
    return history, colors


def _abstract(action: str, colors: list[str]) -> str:
    parsed = parse_action(action)
    return parsed.verb if parsed.color is None else f"{parsed.verb} #{colors.index(parsed.color)}"


def _concrete(abstract: str, colors: list[str]) -> str | None:
    verb, _, rank = abstract.partition(" #")
    if not rank:
        return verb
    return f"{verb} {colors[int(rank)]}" if int(rank) < len(colors) else None


class HistoryOnlyPolicy:
    """Counts of the expert's abstract action per (number of colours, history suffix)."""

    def __init__(self) -> None:
        self.counts: dict[tuple, Counter] = defaultdict(Counter)

    def fit(self, prompts_and_answers) -> HistoryOnlyPolicy:
        for prompt, answer in prompts_and_answers:
            history, colors = _state(prompt)
            target = _abstract(answer, colors)
            abstract = tuple(_abstract(a, colors) for a in history)
            for k in SUFFIXES:
                self.counts[(len(colors), abstract[len(abstract) - k:] if k else ())][target] += 1
        return self

    def predict(self, prompt: str) -> str | None:
        history, colors = _state(prompt)
        abstract = tuple(_abstract(a, colors) for a in history)
        for k in SUFFIXES:
            if k > len(abstract) and k:
                continue
            counter = self.counts.get((len(colors), abstract[len(abstract) - k:] if k else ()))
            if counter:
                for candidate, _ in counter.most_common():
                    action = _concrete(candidate, colors)
                    if action is not None:
                        return action
        return None


def _propose_examples(data: str | Path):
    return [e for e in load_examples([data]) if e.kind == "propose"]


def history_baseline_accuracy(train_data: Sequence[str | Path], held_out_data: str | Path,
                              held_out_from: int = HELD_OUT_FROM, states: int = 2000) -> dict:
    """Fit on the training boards of every ``train_data`` directory; score the first
    ``states`` held-out propose states of ``held_out_data`` (the order eval-vlm
    scores), by verb."""
    fitted = HistoryOnlyPolicy().fit((e.prompt, e.answer) for data in train_data for e in _propose_examples(data)
                                     if not is_held_out(e.task, held_out_from))
    scored = [e for e in _propose_examples(held_out_data) if is_held_out(e.task, held_out_from)][:states]
    right, totals = Counter(), Counter()
    for example in scored:
        verb = parse_action(example.answer).verb
        totals[verb] += 1
        right[verb] += fitted.predict(example.prompt) in example.acceptable
    n = sum(totals.values())
    return {"states": n, "accuracy": round(sum(right.values()) / max(1, n), 4),
            "by_verb": {v: {"states": totals[v], "accuracy": round(right[v] / totals[v], 4)} for v in sorted(totals)}}
