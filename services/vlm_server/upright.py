"""The board-concepts tower's upright reader, trained on collected frames (issue 17).

Whether the held piece lies on its side decides between ``reorient`` and ``insert``,
and the concept head reads it off the slot token at 79 % for the lying pieces (the
token's moments are taken at half resolution, where a lying piece in the gripper is
4x13 pixels): with the true ``upright`` and every other reading read, run 12 scores
88.4 % against 84.4 % (reorient 78.8 -> 99.2). :class:`vision.UprightReader` reads it
from a crop of the frame around the piece at full resolution and the piece's mask.
Here it is trained alone on the pieces off their goal in collected frames (every
state records each piece's facts), with the tower's pixel classifier frozen, and
scored on held-out boards by class and by where the piece is (held, elsewhere).

The result is a board-concepts checkpoint whose read concepts take ``upright`` of the
pieces read off their goal from this reader.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from services.common.actions import COLORS
from services.common.training_log import TrainingLog
from services.sim_worker.assembly.tasksets import HELD_OUT_FROM

from .heights import (
    predict_cases,
    pretrain_concepts_reader_checkpoint,
    reader_fingerprint,
    train_reader_epochs,
)
from .perception import _frames, _training_and_held_out_states
from .vision import ColorSlotVisionModel


@dataclass
class UprightPretraining:
    data: list[str]  # collect output directories of training boards
    held_out: str  # a collect output directory of held-out boards, scored after every epoch
    states: int = 8000  # training states sampled (their current frame's pieces off the goal)
    held_out_states: int = 1000
    epochs: int = 6
    batch_size: int = 64  # pieces per step
    lr: float = 2e-3
    channels: int = 24  # the reader's width (a tower without a reader gets one)
    crop: int = 48  # pixels at the input's resolution
    held_out_from: int = HELD_OUT_FROM
    seed: int = 0

    def fingerprint(self) -> str:
        return reader_fingerprint(self)


@dataclass
class UprightCases:
    """One crop per piece off its goal (uint8 RGB and mask) with its label."""

    crops: torch.Tensor  # [N, 4, crop, crop] uint8
    upright: torch.Tensor  # [N] float
    held: torch.Tensor  # [N] bool

    def inputs(self, rows: torch.Tensor, flip: bool = False) -> torch.Tensor:
        x = self.crops[rows].float() / 255
        return x.flip(-1) if flip else x  # a mirror image stands as the piece does


def upright_cases(tower: ColorSlotVisionModel, processor, states: list) -> UprightCases:
    """The crops the tower's reader would see of every piece off its goal in the
    current frames of ``states`` ((paths, labels) as perception samples them)."""
    crops, upright, held = [], [], []
    batch = 32
    for start, pixels in zip(range(0, len(states), batch), _frames(processor, [s[0][1] for s in states], batch),
                             strict=True):
        chunk = states[start:start + batch]
        rows, colors = [], []
        for b, (_, label) in enumerate(chunk):
            for color in label.colors:
                facts = label.facts[color]
                if not facts["at_goal"]:
                    rows.append(b)
                    colors.append(COLORS.index(color))
                    upright.append(float(facts["upright"]))
                    held.append(bool(facts["held"]))
        if not rows:
            continue
        with torch.no_grad():
            pixels = pixels.float()
            cut = tower.piece_crops(pixels, tower.masks(pixels), torch.tensor(rows), torch.tensor(colors))
        crops.append((cut * 255).round().to(torch.uint8))
    if not crops:
        raise ValueError("no piece off its goal in the sampled states")
    return UprightCases(torch.cat(crops), torch.tensor(upright), torch.tensor(held))


def upright_scores(logits: torch.Tensor, data: UprightCases) -> dict:
    right = (logits > 0) == (data.upright > 0.5)

    def share(mask: torch.Tensor) -> dict:
        accuracy = round(float(right[mask].float().mean()), 4) if mask.any() else None
        return {"cases": int(mask.sum()), "accuracy": accuracy}

    truth = data.upright > 0.5
    return {"pieces": len(right), "accuracy": round(float(right.float().mean()), 4),
            "upright": share(truth), "lying": share(~truth), "held": share(data.held),
            "held_lying": share(data.held & ~truth), "elsewhere": share(~data.held)}


def train_upright_reader(tower: ColorSlotVisionModel, processor, settings: UprightPretraining,
                         resume: Path | None = None, progress: bool = True, stop: threading.Event | None = None,
                         log: TrainingLog | None = None) -> dict:
    """Train ``tower.upright_reader`` in place; held-out scores after every epoch. With
    ``resume``, a point is written after every epoch and a run started again goes on
    from the last one."""
    started = time.time()
    fitted, scored_states = _training_and_held_out_states(settings.data, settings.held_out, settings.held_out_from,
                                                          settings.states, settings.held_out_states, settings.seed)
    train, scored = upright_cases(tower, processor, fitted), upright_cases(tower, processor, scored_states)
    if progress:
        print(f"upright: {len(train.upright)} training pieces ({int((train.upright < 0.5).sum())} lying) of "
              f"{len(fitted)} states, {len(scored.upright)} held-out, read in {time.time() - started:.0f} s",
              flush=True)
    reader = tower.upright_reader
    history, elapsed = train_reader_epochs(
        reader, settings, len(train.upright), resume, progress, "upright",
        lambda rows, flip: nn.functional.binary_cross_entropy_with_logits(reader(train.inputs(rows, flip)),
                                                                          train.upright[rows]),
        lambda: upright_scores(predict_cases(reader, scored.inputs, len(scored.upright)), scored), stop, log)
    return {"train_states": len(fitted), "train_pieces": len(train.upright), "held_out_states": len(scored_states),
            "held_out_pieces": len(scored.upright), "history": history,
            "final": history[-1] if history else None, "train_seconds": round(elapsed, 1)}


def pretrain_upright_checkpoint(settings: UprightPretraining, out: str | Path, init: str,
                                progress: bool = True, stop: threading.Event | None = None,
                                report_to: Sequence[str] = ()) -> dict:
    """Load ``init`` (a board-concepts checkpoint; one without an upright reader gets a
    fresh one), train the reader, save the checkpoint to ``out`` with
    ``upright_record.json`` beside it (:func:`heights.pretrain_concepts_reader_checkpoint`)."""

    def fit_reader(tower: ColorSlotVisionModel) -> bool:
        grown = not tower.config.upright_channels
        if grown or (tower.config.upright_channels, tower.config.upright_crop) != (settings.channels, settings.crop):
            torch.manual_seed(settings.seed)
            tower.add_upright_reader(settings.channels, settings.crop)
        return grown

    return pretrain_concepts_reader_checkpoint(settings, out, init, "upright", "upright reader", fit_reader,
                                               train_upright_reader, progress, stop, report_to)
