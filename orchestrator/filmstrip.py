"""The filmstrip of one episode (the paper's Fig. "filmstrip", DESIGN.md section 6).

A header line (mode, task seed, init seed, success, steps), then a grid of cells,
``columns`` to a row:

* the goal image, with a green border;
* one cell per step: the observation before that step, with the action executed
  written under it (in orange, marked "not executed" with "refused: <reason>", when
  the simulator refused it or the planner produced no legal action), the original
  proposal in grey and struck through ("revised from: ...") when reflection revised
  it (``step["proposed"]``), and the future imagined at that step (``future_NNN``)
  next to the observation with a red border;
* a last cell with the observation after the last step (``final``, or ``latest``
  while the episode is still running).

A frame that is missing (or cannot be decoded) is drawn as a grey placeholder, so
a filmstrip of a partial or pruned run still renders. Pure PIL with its default
font; the same record and frames always give the same PNG bytes.

The captions (:func:`header`, :func:`step_labels`, :func:`final_label`) and the
drawing of one image slot and one caption line (:func:`draw_slot`,
:func:`draw_label`, :func:`load_frame`) are shared with the episode video
(:mod:`orchestrator.video`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont, ImageOps

from services.common.images import decode_image, image_to_png_bytes

from .episode import FrameSource, future_frame, obs_frame

THUMB = 160  # side of each image in the strip, pixels
BORDER = 4  # width of the goal/future borders
PAD = 8  # margin around the strip and between cells
GAP = 4  # between an observation and its imagined future
LINE_H = 13  # one line of the default font
LABEL_LINES = 3  # action, proposal, reason

BACKGROUND = (255, 255, 255)
PLACEHOLDER = (200, 200, 200)
PLACEHOLDER_TEXT = (90, 90, 90)
GOAL_BORDER = (0, 170, 0)
FUTURE_BORDER = (220, 0, 0)
TEXT = (0, 0, 0)
PROPOSED_TEXT = (140, 140, 140)
NOT_EXECUTED_TEXT = (200, 90, 0)

_ELLIPSIS = "..."


@dataclass(frozen=True)
class Label:
    """One caption line: its text, colour, and where a strike-through starts."""

    text: str
    color: tuple[int, int, int] = TEXT
    struck_from: str | None = None  # strike through the text after this prefix


@dataclass(frozen=True)
class _Cell:
    image: str  # frame name
    border: tuple[int, int, int] | None
    future: str | None  # frame name of the imagined future, drawn with a red border
    labels: tuple[Label, ...]


def render_filmstrip(record: Mapping[str, Any], frames: FrameSource | None, columns: int = 8, *,
                     thumb: int = THUMB) -> bytes:
    """PNG bytes of the filmstrip of ``record`` (an ``EpisodeRecord.to_json()``),
    images read from ``frames`` (names as in :mod:`orchestrator.episode`)."""
    if columns < 1:
        raise ValueError(f"columns must be at least 1, got {columns}")
    if thumb < 16:
        raise ValueError(f"thumb must be at least 16 pixels, got {thumb}")
    font = ImageFont.load_default()
    cells = _cells(record)
    slot = thumb + 2 * BORDER
    any_future = any(cell.future is not None for cell in cells)
    cell_w = 2 * slot + GAP if any_future else slot
    cell_h = slot + 2 + LABEL_LINES * LINE_H
    per_row = min(columns, len(cells))
    rows = -(-len(cells) // columns)
    header_h = PAD + LINE_H + PAD
    width = PAD + per_row * (cell_w + PAD)
    height = header_h + rows * (cell_h + PAD)
    canvas = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(canvas)
    draw.text((PAD, PAD), fit(header(record), width - 2 * PAD, font), fill=TEXT, font=font)
    cache: dict[str, Image.Image | None] = {}
    for i, cell in enumerate(cells):
        x = PAD + (i % columns) * (cell_w + PAD)
        y = header_h + (i // columns) * (cell_h + PAD)
        draw_slot(canvas, draw, font, x, y, thumb, load_frame(frames, cell.image, cache), cell.border)
        if cell.future is not None:
            draw_slot(canvas, draw, font, x + slot + GAP, y, thumb, load_frame(frames, cell.future, cache),
                      FUTURE_BORDER)
        for line, label in enumerate(cell.labels[:LABEL_LINES]):
            draw_label(draw, font, x, y + slot + 2 + line * LINE_H, cell_w, label)
    return image_to_png_bytes(np.asarray(canvas, dtype=np.uint8))


# --------------------------------------------------------------------------- content


def header(record: Mapping[str, Any]) -> str:
    """The one-line summary of the episode: mode, seeds, success, steps (and status
    when it did not complete)."""
    task = record.get("task") or {}
    seed = task.get("seed", "?") if isinstance(task, Mapping) else "?"
    steps = record.get("steps") or []
    parts = [
        f"mode: {record.get('mode', '?')}",
        f"task seed: {seed}",
        f"init seed: {record.get('init_seed', '?')}",
        f"success: {'yes' if record.get('success') else 'no'}",
        f"steps: {len(steps)}",
    ]
    status = record.get("status")
    if status and status != "completed":
        parts.append(f"status: {status}")
    return " | ".join(parts)


def step_index(step: Mapping[str, Any], position: int) -> int:
    """The step's index (its frames are ``obs_<index>`` and ``future_<index>``)."""
    return int(step.get("index", position))


def step_labels(step: Mapping[str, Any], position: int, prefix: str = "") -> tuple[Label, ...]:
    """The caption of one step (at most :data:`LABEL_LINES` lines): ``<prefix><index>:
    <action>`` (orange and "(not executed)" when it did not execute), ``revised from:
    <proposal>`` struck through when reflection changed the proposal, ``refused:
    <reason>`` when it did not execute."""
    action = str(step.get("action", ""))
    executed = bool(step.get("executed", True))
    labels = [Label(f"{prefix}{step_index(step, position)}: {action}" + ("" if executed else " (not executed)"),
                    TEXT if executed else NOT_EXECUTED_TEXT)]
    proposed = step.get("proposed")
    if proposed:
        revised = "revised from: "
        labels.append(Label(revised + str(proposed), PROPOSED_TEXT, struck_from=revised))
    if not executed and step.get("reason"):
        labels.append(Label(f"refused: {step['reason']}", NOT_EXECUTED_TEXT))
    return tuple(labels)


def final_label(record: Mapping[str, Any]) -> Label:
    """The caption of the observation after the last step: ``latest`` while running,
    else ``final: success`` or ``final: not solved``."""
    if record.get("status", "completed") == "running":
        return Label("latest")
    return Label("final: " + ("success" if record.get("success") else "not solved"))


def final_index(record: Mapping[str, Any]) -> int:
    """The index of the observation after the last step (``obs_<index>``)."""
    steps = list(record.get("steps") or [])
    return step_index(steps[-1], len(steps) - 1) + 1 if steps else 0


def _cells(record: Mapping[str, Any]) -> list[_Cell]:
    cells = [_Cell("goal", GOAL_BORDER, None, (Label("goal"),))]
    for position, step in enumerate(record.get("steps") or []):
        index = step_index(step, position)
        future = future_frame(index) if step.get("imagined") else None
        cells.append(_Cell(obs_frame(index), None, future, step_labels(step, position)))
    cells.append(_Cell(obs_frame(final_index(record)), None, None, (final_label(record),)))
    return cells


# --------------------------------------------------------------------------- drawing


def load_frame(frames: FrameSource | None, name: str,
               cache: dict[str, Image.Image | None]) -> Image.Image | None:
    """The frame as an RGB image, or ``None`` when it is missing or unreadable."""
    if name not in cache:
        image = None
        if frames is not None:
            try:
                payload = frames.get(name)
                if payload is not None:
                    image = Image.fromarray(decode_image(payload))
            except (OSError, ValueError):  # ImageError is a ValueError: unreadable is as good as missing
                image = None
        cache[name] = image
    return cache[name]


def draw_slot(canvas: Image.Image, draw: ImageDraw.ImageDraw, font: ImageFont.ImageFont, x: int, y: int,
              thumb: int, image: Image.Image | None, border: tuple[int, int, int] | None, *,
              placeholder: str = "missing", placeholder_fill: tuple[int, int, int] = PLACEHOLDER) -> None:
    """``image`` fitted into a ``thumb`` square at ``(x + BORDER, y + BORDER)`` (when
    ``None``, a ``placeholder_fill`` square saying ``placeholder``), framed in
    ``border`` when given."""
    ix, iy = x + BORDER, y + BORDER
    if image is None:
        draw.rectangle((ix, iy, ix + thumb - 1, iy + thumb - 1), fill=placeholder_fill)
        text = placeholder
        tw = draw.textlength(text, font=font)
        draw.text((ix + (thumb - tw) / 2, iy + (thumb - LINE_H) / 2), text, fill=PLACEHOLDER_TEXT, font=font)
    else:
        small = ImageOps.contain(image, (thumb, thumb), method=Image.Resampling.BILINEAR)
        canvas.paste(small, (ix + (thumb - small.width) // 2, iy + (thumb - small.height) // 2))
    if border is not None:
        side = thumb + 2 * BORDER
        draw.rectangle((x, y, x + side - 1, y + side - 1), outline=border, width=BORDER)


def draw_label(draw: ImageDraw.ImageDraw, font: ImageFont.ImageFont, x: int, y: int, width: int,
               label: Label) -> None:
    """One caption line at ``(x, y)``, cut to ``width`` pixels."""
    text = fit(label.text, width, font)
    draw.text((x, y), text, fill=label.color, font=font)
    if label.struck_from is not None and text.startswith(label.struck_from):
        start = x + draw.textlength(label.struck_from, font=font)
        end = x + draw.textlength(text, font=font)
        top, bottom = font.getbbox("x")[1::2]
        mid = y + (top + bottom) // 2
        draw.line((start, mid, end, mid), fill=label.color, width=1)


def fit(text: str, width: float, font: ImageFont.ImageFont) -> str:
    """``text`` on one line, cut with an ellipsis to fit ``width`` pixels."""
    text = " ".join(text.split())
    if font.getlength(text) <= width:
        return text
    lo, hi = 0, len(text)
    while lo < hi:  # the longest prefix that fits with the ellipsis
        mid = (lo + hi + 1) // 2
        if font.getlength(text[:mid].rstrip() + _ELLIPSIS) <= width:
            lo = mid
        else:
            hi = mid - 1
    return text[:lo].rstrip() + _ELLIPSIS


__all__ = [
    "FUTURE_BORDER",
    "GOAL_BORDER",
    "THUMB",
    "Label",
    "draw_label",
    "draw_slot",
    "final_index",
    "final_label",
    "fit",
    "header",
    "load_frame",
    "render_filmstrip",
    "step_index",
    "step_labels",
]
