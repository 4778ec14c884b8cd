"""The board-concepts tower's pair reader, trained on rendered goals (issue 17).

Which piece must go in before which is what the removal states ask for (a piece in
the board before one it rests on has to come out), and one height per colour cannot
say it: two pieces far apart are unrelated whatever their tops. :class:`vision.PairReader`
reads it for one ordered pair of colours from the goal's board window and the two
colours' masks. Here it is trained alone on the goals of many boards (``reflectvlm
render-goals``) against the generator's must-precede relation, with the tower's pixel
classifier frozen for the masks, and scored on held-out boards by class (must
precede / need not) and by colour (the whole set of pieces before it right).

The result is a board-concepts checkpoint whose concepts carry the relations in the
frames that show a goal (``vision.RELATIONS``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.common.actions import COLORS
from services.common.training_log import TrainingLog

from .heights import (
    GoalCases,
    HeightPretraining,
    goal_cases,
    predict_cases,
    pretrain_concepts_reader_checkpoint,
    train_reader_epochs,
)
from .perception import must_precede
from .vision import ColorSlotVisionModel


@dataclass
class RelationPretraining(HeightPretraining):
    """The height reader's settings (goal shards, batches of cases, a constant
    learning rate, resumable by epoch), for the pair reader."""

    epochs: int = 4


@dataclass
class PairCases:
    """Every ordered pair of readable colours in each goal frame, with its label."""

    goals: GoalCases
    pairs: torch.Tensor  # [M, 3] long: (frame, colour a, colour b)
    precedes: torch.Tensor  # [M] float: must a go in before b

    def inputs(self, rows: torch.Tensor, flip: bool = False) -> torch.Tensor:
        frames, a, b = self.pairs[rows, 0], self.pairs[rows, 1], self.pairs[rows, 2]
        g = self.goals
        x = torch.cat([g.windows[frames], g.masks[frames, a][:, None], g.masks[frames, b][:, None]], 1).float() / 255
        return x.flip(-1) if flip else x  # a mirror image keeps which piece rests on which


def pair_cases(goals: GoalCases) -> PairCases:
    by_frame: dict[int, list[int]] = {}
    for frame, c in goals.cases.tolist():
        by_frame.setdefault(frame, []).append(c)
    pairs, labels = [], []
    for frame, colors in by_frame.items():
        before = must_precede(goals.seeds[frame])
        for a in colors:
            for b in colors:
                if a != b:
                    pairs.append((frame, a, b))
                    labels.append(float(before[(COLORS[a], COLORS[b])]))
    return PairCases(goals, torch.tensor(pairs, dtype=torch.long), torch.tensor(labels))


def relation_scores(logits: torch.Tensor, data: PairCases) -> dict:
    """Accuracy per ordered pair by class, and per colour: the share whose whole set of
    pieces that must go before it is read right."""
    guess = logits > 0
    truth = data.precedes > 0.5
    right = guess == truth
    per_colour: dict[tuple[int, int], bool] = {}
    for (frame, _a, b), ok in zip(data.pairs.tolist(), right.tolist(), strict=True):
        per_colour[(frame, b)] = per_colour.get((frame, b), True) and ok
    return {"pairs": len(truth), "accuracy": round(float(right.float().mean()), 4),
            "must_precede": {"cases": int(truth.sum()), "accuracy": round(float(right[truth].float().mean()), 4)},
            "need_not": {"cases": int((~truth).sum()), "accuracy": round(float(right[~truth].float().mean()), 4)},
            "colour_sets_exact": round(float(np.mean(list(per_colour.values()))), 4)}


def train_pair_reader(tower: ColorSlotVisionModel, processor, settings: RelationPretraining,
                      resume: Path | None = None, progress: bool = True, stop: threading.Event | None = None,
                      log: TrainingLog | None = None) -> dict:
    """Train ``tower.pair_reader`` in place; held-out scores after every epoch. With
    ``resume``, a point is written after every epoch and a run started again goes on
    from the last one."""
    if not getattr(tower.config, "concept_hidden", 0):
        raise ValueError("this tower has no pair reader: it needs a board-concepts tower (reflectvlm "
                         "pretrain-concepts)")
    started = time.time()
    train = pair_cases(goal_cases(tower, processor, settings.goals, settings.held_out_from, False,
                                  settings.max_goals))
    scored = pair_cases(goal_cases(tower, processor, settings.held_out_goals, settings.held_out_from, True))
    if progress:
        print(f"relations: {len(train.goals.seeds)} training goals ({len(train.precedes)} ordered pairs, "
              f"{int(train.precedes.sum())} must precede), {len(scored.goals.seeds)} held-out "
              f"({len(scored.precedes)} pairs), read in {time.time() - started:.0f} s", flush=True)
    reader = tower.pair_reader
    history, elapsed = train_reader_epochs(
        reader, settings, len(train.precedes), resume, progress, "relations",
        lambda rows, flip: nn.functional.binary_cross_entropy_with_logits(reader(train.inputs(rows, flip)),
                                                                          train.precedes[rows]),
        lambda: relation_scores(predict_cases(reader, scored.inputs, len(scored.precedes)), scored), stop, log)
    return {"train_goals": len(train.goals.seeds), "train_pairs": len(train.precedes),
            "held_out_goals": len(scored.goals.seeds), "history": history,
            "final": history[-1] if history else None, "train_seconds": round(elapsed, 1)}


def pretrain_relations_checkpoint(settings: RelationPretraining, out: str | Path, init: str,
                                  progress: bool = True, stop: threading.Event | None = None,
                                  report_to: Sequence[str] = ()) -> dict:
    """Load ``init`` (a board-concepts checkpoint), train its pair reader, save the
    checkpoint to ``out`` with ``relations_record.json`` beside it
    (:func:`heights.pretrain_concepts_reader_checkpoint`; every such tower has a pair
    reader, so none is grown)."""
    return pretrain_concepts_reader_checkpoint(settings, out, init, "relations", "pair reader",
                                               lambda tower: False, train_pair_reader, progress, stop, report_to)
