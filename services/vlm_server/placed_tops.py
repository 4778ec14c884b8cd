"""The board-concepts tower's placed-top reader, trained on collected frames (issue 17).

The concepts' ``top`` of a colour is its goal top when the piece sits in its place
(``perception.true_concepts``). With the true tops the shipped planner scores 91.45 %
of held-out states against 89.05 % as it reads them, and 90.85 % with the true value
only where the tower already reads a top (``scripts/probe_true_top.py
exact_where_read``): the values, not which pieces get one, carry the gain. The height
reader that reads them is trained on rendered goals alone (heights.py), where every
piece is in its place; current frames show half-built boards, pieces stuck above
their slots, the gripper over the board. :class:`vision.PlacedTopReader` (the height
reader's design with the window's coordinates as inputs) is trained here on the pieces
at their goal in the current frames of collected states and in their goal frames,
against the simulator's goal tops. It starts as a copy of the height reader; the
first reader keeps feeding the slot tokens, so the other concepts read exactly as
before, and the concept head still decides which pieces are in their place.
"""

from __future__ import annotations

import json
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
    GoalCases,
    order_of_guesses,
    predict_cases,
    pretrain_concepts_reader_checkpoint,
    reader_fingerprint,
    train_reader_epochs,
)
from .perception import _frames, _training_and_held_out_states
from .vision import TOP_SCALE, ColorSlotVisionModel


@dataclass
class PlacedTopPretraining:
    data: list[str]  # collect output directories of training boards
    held_out: str  # a collect output directory of held-out boards, scored after every epoch
    states: int = 8000  # training states sampled (their current frames, and their episodes' goal frames)
    held_out_states: int = 1000
    epochs: int = 4
    batch_size: int = 64  # (frame, colour) cases per step
    lr: float = 1e-3
    channels: int = 0  # the reader's width (0: the height reader's, and a copy of it when extra_stages is 0)
    extra_stages: int = 0  # (conv, pool) stages beyond the height reader's three (vision._MaskedWindowReader)
    held_out_from: int = HELD_OUT_FROM
    seed: int = 0

    def fingerprint(self) -> str:
        return reader_fingerprint(self)


@dataclass
class PlacedTopCases:
    """Current and goal frames as the reader sees them (uint8, as :class:`heights.GoalCases`)
    and one case per piece at its goal that the tower reads in the window, with its goal
    top and whether the frame is a goal frame."""

    windows: torch.Tensor  # [N, 3, h, w] uint8: the board's window
    masks: torch.Tensor  # [N, len(COLORS), h, w] uint8: soft colour masks x 255
    befores: list[dict[tuple[str, str], bool]]  # per frame: its board's must-precede table
    cases: torch.Tensor  # [M, 2] long: (frame, colour index)
    tops: torch.Tensor  # [M] float: the goal top, voxels
    goal_frame: torch.Tensor  # [M] bool
    hidden: int = 0  # pieces at their goal too hidden in the window to be read

    inputs = GoalCases.inputs


def placed_top_cases(tower: ColorSlotVisionModel, processor, states: list, batch: int = 32) -> PlacedTopCases:
    """One case per piece at its goal that the tower reads in the board's window
    (present_colors), in the current frame of every state of ``states`` ((paths,
    labels) as perception samples them) and in the goal frame of every episode they
    come from (once each)."""
    frames, seen_goals = [], set()
    for (goal_path, current_path, *_), label in states:
        frames.append((current_path, label, False))
        if goal_path not in seen_goals:
            seen_goals.add(goal_path)
            frames.append((goal_path, label, True))
    windows, masks, befores, cases, tops, goal_frame = [], [], [], [], [], []
    hidden = 0
    for start, pixels in zip(range(0, len(frames), batch), _frames(processor, [f[0] for f in frames], batch),
                             strict=True):
        with torch.no_grad():
            window, board = tower.board_masks(pixels.float())
        present = tower.present_colors(board)
        for k, (_, label, is_goal) in enumerate(frames[start:start + batch]):
            frame = len(befores)
            befores.append(label.precedes)
            for color in label.colors:
                c = COLORS.index(color)
                if not (is_goal or label.facts[color]["at_goal"]):
                    continue
                if not present[k, c]:
                    hidden += 1
                    continue
                cases.append((frame, c))
                tops.append(float(label.tops[color]))
                goal_frame.append(is_goal)
        windows.append((window * 255).round().to(torch.uint8))
        masks.append((board[:, : len(COLORS)] * 255).round().to(torch.uint8))
    if not cases:
        raise ValueError("no piece at its goal in the sampled states shows in the board's window")
    return PlacedTopCases(torch.cat(windows), torch.cat(masks), befores, torch.tensor(cases, dtype=torch.long),
                          torch.tensor(tops), torch.tensor(goal_frame), hidden)


def placed_top_scores(predicted: torch.Tensor, data: PlacedTopCases) -> dict:
    """How well the reader's tops (``predicted``, voxels, one per case) serve the planner,
    on current and goal frames apart: the mean error, the share within half a voxel of
    the goal top (the tops are whole voxels), and how they order the frame's related
    pairs of pieces in place."""
    result = {"cases": len(predicted), "hidden": data.hidden}
    for name, cases in (("current", ~data.goal_frame), ("goal", data.goal_frame)):
        guesses: list[dict[str, float]] = [{} for _ in data.befores]
        for (frame, c), value in zip(data.cases[cases].tolist(), predicted[cases].tolist(), strict=True):
            guesses[frame][COLORS[c]] = value
        kept = [k for k, guess in enumerate(guesses) if guess]
        order = order_of_guesses([guesses[k] for k in kept], [data.befores[k] for k in kept])
        error = (predicted[cases] - data.tops[cases]).abs()
        result[name] = {"cases": int(cases.sum()),
                        "top_error_voxels": round(float(error.mean()), 3) if cases.any() else None,
                        "within_half_voxel": round(float((error < 0.5).float().mean()), 4) if cases.any() else None,
                        "order_on_related_pairs": order["order_on_related_pairs"],
                        "related_pairs": order["related_pairs"]}
    return result


def train_placed_top_reader(tower: ColorSlotVisionModel, processor, settings: PlacedTopPretraining,
                            resume: Path | None = None, progress: bool = True, stop: threading.Event | None = None,
                            log: TrainingLog | None = None) -> dict:
    """Train ``tower.placed_top_reader`` in place; held-out scores before training and
    after every epoch. With ``resume``, a point is written after every epoch and a run
    started again goes on from the last one."""
    if not tower.config.placed_top_channels:
        raise ValueError("this tower has no placed-top reader (placed_top_channels 0): add_placed_top_reader first")
    started = time.time()
    fitted, scored_states = _training_and_held_out_states(settings.data, settings.held_out, settings.held_out_from,
                                                          settings.states, settings.held_out_states, settings.seed)
    train, scored = placed_top_cases(tower, processor, fitted), placed_top_cases(tower, processor, scored_states)
    reader = tower.placed_top_reader

    def held_out_scores() -> dict:
        return placed_top_scores(predict_cases(reader, scored.inputs, len(scored.tops)), scored)

    before = held_out_scores()
    if progress:
        print(f"placed tops: {len(train.tops)} training pieces in place ({int(train.goal_frame.sum())} in goals) of "
              f"{len(fitted)} states, {len(scored.tops)} held-out, read in {time.time() - started:.0f} s; "
              f"before training: {json.dumps(before)}", flush=True)
    history, elapsed = train_reader_epochs(
        reader, settings, len(train.tops), resume, progress, "placed_tops",
        lambda rows, flip: nn.functional.smooth_l1_loss(reader(train.inputs(rows, flip)) / TOP_SCALE,
                                                        train.tops[rows] / TOP_SCALE),
        held_out_scores, stop, log)
    return {"train_states": len(fitted), "train_cases": len(train.tops), "held_out_states": len(scored_states),
            "held_out_cases": len(scored.tops), "before": before, "history": history,
            "final": history[-1] if history else None, "train_seconds": round(elapsed, 1)}


def pretrain_placed_tops_checkpoint(settings: PlacedTopPretraining, out: str | Path, init: str,
                                    progress: bool = True, stop: threading.Event | None = None,
                                    report_to: Sequence[str] = ()) -> dict:
    """Load ``init`` (a board-concepts checkpoint; one without a placed-top reader of
    these settings gets one: a copy of its height reader at its width and no extra
    stages, else afresh), train the reader, save the checkpoint to ``out`` with
    ``placed_tops_record.json`` beside it (:func:`heights.pretrain_concepts_reader_checkpoint`)."""

    def fit_reader(tower: ColorSlotVisionModel) -> bool:
        channels = settings.channels or tower.config.height_channels
        grown = (tower.config.placed_top_channels, tower.config.placed_top_extra_stages) != (channels,
                                                                                              settings.extra_stages)
        if grown:
            torch.manual_seed(settings.seed)
            tower.add_placed_top_reader(channels, settings.extra_stages)
        return grown

    return pretrain_concepts_reader_checkpoint(settings, out, init, "placed_tops", "placed-top reader", fit_reader,
                                               train_placed_top_reader, progress, stop, report_to)
