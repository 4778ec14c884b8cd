"""The video of one episode: one frame per step, as an MP4 browsers play (issue 21).

Each frame shows the goal (green border) beside the observation before the step and,
when the episode imagined anything, the future imagined at that step (red border; a
blank panel of the same size at a step that imagined nothing, so the size stays
fixed). Under them the step's caption, the same as the filmstrip's
(:func:`orchestrator.filmstrip.step_labels`): ``step N: <action>``, ``revised from:
<proposal>`` when reflection changed it, ``refused: <reason>`` when it did not
execute. A last frame shows the observation after the last step (``final: success``
or ``final: not solved``): ``steps + 1`` frames in all.

H.264 in yuv420p with the moov atom first (``+faststart``), sizes a multiple of 16:
what Chrome and Firefox play in a ``<video>`` tag. ``fps`` is steps per second
(:data:`DEFAULT_FPS`: each step held one second).

:func:`episode_video_frames` is pure; :func:`write_video` writes a file atomically
(a temporary file beside it, then a rename); :func:`render_video` gives the bytes.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from .episode import FrameSource, future_frame, obs_frame
from .filmstrip import (
    BACKGROUND,
    BORDER,
    FUTURE_BORDER,
    GOAL_BORDER,
    LABEL_LINES,
    LINE_H,
    PAD,
    TEXT,
    Label,
    draw_label,
    draw_slot,
    final_index,
    final_label,
    fit,
    header,
    load_frame,
    step_index,
    step_labels,
)

VIDEO_THUMB = 256  # side of each panel, pixels
DEFAULT_FPS = 1.0  # steps per second
MIN_FPS = 0.1  # a step every 10 s
MAX_FPS = 30.0
MACRO_BLOCK = 16  # frame sizes are a multiple of this (H.264 macroblocks; yuv420p needs even)
QUALITY = 7  # imageio's 1..10 (libx264 -crf 15): captions stay sharp
BLANK = (240, 240, 240)  # the future panel at a step that imagined nothing
TITLE_TEXT = (90, 90, 90)


class NoFramesError(ValueError):
    """The episode has no frames to make a video of (they were not kept, or expired)."""


def episode_video_frames(record: Mapping[str, Any], frames: FrameSource | None, *,
                         thumb: int = VIDEO_THUMB) -> list[np.ndarray]:
    """The frames of the video of ``record`` (an ``EpisodeRecord.to_json()``), images
    read from ``frames`` (names as in :mod:`orchestrator.episode`): ``steps + 1``
    ``(height, width, 3)`` ``uint8`` arrays of one size, both a multiple of 16.

    A missing step image is a grey placeholder (as in the filmstrip); no goal image
    at all means the frames were not kept: :class:`NoFramesError`."""
    if thumb < 16:
        raise ValueError(f"thumb must be at least 16 pixels, got {thumb}")
    cache: dict[str, Image.Image | None] = {}
    if load_frame(frames, "goal", cache) is None:
        raise NoFramesError("the episode has no frames: expected a 'goal' image beside 'obs_000', 'obs_001', ... "
                            "(frames are kept only for the episodes given a frame store: `reflectvlm eval "
                            "--filmstrips N` keeps the first N tasks'; the API's expire with the record)")
    steps = list(record.get("steps") or [])
    with_future = any(step.get("imagined") for step in steps)
    shots: list[tuple[str, str | None, tuple[Label, ...]]] = []  # observation, future, caption
    for position, step in enumerate(steps):
        index = step_index(step, position)
        shots.append((obs_frame(index), future_frame(index) if step.get("imagined") else None,
                      step_labels(step, position, prefix="step ")))
    shots.append((obs_frame(final_index(record)), None, (final_label(record),)))

    font = ImageFont.load_default()
    slot = thumb + 2 * BORDER
    panels = 3 if with_future else 2
    width = _round_up(PAD + panels * (slot + PAD))
    top = PAD + LINE_H + PAD
    caption_y = top + slot + 2 + LINE_H + PAD
    height = _round_up(caption_y + LABEL_LINES * LINE_H + PAD)
    title = fit(header(record), width - 2 * PAD, font)
    out = []
    for obs, future, labels in shots:
        canvas = Image.new("RGB", (width, height), BACKGROUND)
        draw = ImageDraw.Draw(canvas)
        draw.text((PAD, PAD), title, fill=TEXT, font=font)
        columns: list[tuple[str, str | None, tuple[int, int, int] | None]] = [  # title, frame, border
            ("goal", "goal", GOAL_BORDER), ("observation", obs, None)]
        if with_future:
            columns.append(("imagined future", future, FUTURE_BORDER) if future else ("", None, None))
        for column, (name, frame, border) in enumerate(columns):
            x = PAD + column * (slot + PAD)
            if frame is None:  # nothing imagined at this step: a blank panel keeps the size
                draw_slot(canvas, draw, font, x, top, thumb, None, None, placeholder="nothing imagined",
                          placeholder_fill=BLANK)
            else:
                draw_slot(canvas, draw, font, x, top, thumb, load_frame(frames, frame, cache), border)
            draw_label(draw, font, x, top + slot + 2, slot, Label(name, TITLE_TEXT))
        for line, label in enumerate(labels[:LABEL_LINES]):
            draw_label(draw, font, PAD, caption_y + line * LINE_H, width - 2 * PAD, label)
        out.append(np.asarray(canvas, dtype=np.uint8))
    return out


def write_video(path: Path, frames: Sequence[np.ndarray], fps: float = DEFAULT_FPS) -> Path:
    """Encode ``frames`` (one size, a multiple of 16, RGB ``uint8``) as an H.264 MP4 at
    ``path``, ``fps`` frames a second, atomically: a temporary file in the same
    directory, renamed over ``path`` once complete. Returns ``path``."""
    import imageio.v2 as imageio  # with imageio-ffmpeg's own ffmpeg binary

    path = Path(path)
    _check_frames(frames, fps)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp.mp4")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        writer = imageio.get_writer(tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264",
                                    pixelformat="yuv420p", quality=QUALITY, macro_block_size=MACRO_BLOCK,
                                    ffmpeg_log_level="error", ffmpeg_params=["-movflags", "+faststart"])
        try:
            for frame in frames:
                writer.append_data(frame)
        finally:
            writer.close()
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def encode_video(frames: Sequence[np.ndarray], fps: float = DEFAULT_FPS) -> bytes:
    """The MP4 bytes :func:`write_video` would write."""
    with tempfile.TemporaryDirectory(prefix="reflectvlm-video-") as tmp:
        return write_video(Path(tmp) / "episode.mp4", frames, fps).read_bytes()


def render_video(record: Mapping[str, Any], frames: FrameSource | None, fps: float = DEFAULT_FPS, *,
                 thumb: int = VIDEO_THUMB) -> bytes:
    """The MP4 bytes of the video of ``record``; :class:`NoFramesError` without frames."""
    return encode_video(episode_video_frames(record, frames, thumb=thumb), fps)


def _check_frames(frames: Sequence[np.ndarray], fps: float) -> None:
    if not MIN_FPS <= fps <= MAX_FPS:
        raise ValueError(f"fps must be in [{MIN_FPS:g}, {MAX_FPS:g}] (steps a second), got {fps}")
    if not frames:
        raise ValueError("a video needs at least one frame, got none")
    first = frames[0]
    for i, frame in enumerate(frames):
        if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            got = f"{frame.dtype} {frame.shape}" if isinstance(frame, np.ndarray) else type(frame).__name__
            raise ValueError(f"frame {i}: expected a (height, width, 3) uint8 array, got {got}")
        if frame.shape != first.shape:
            raise ValueError(f"frame {i}: expected the size of frame 0 {first.shape[:2]}, got {frame.shape[:2]}")
    if first.shape[0] % MACRO_BLOCK or first.shape[1] % MACRO_BLOCK:
        raise ValueError(f"frame sizes must be multiples of {MACRO_BLOCK}, got {first.shape[1]}x{first.shape[0]}")


def _round_up(pixels: int) -> int:
    return -(-pixels // MACRO_BLOCK) * MACRO_BLOCK


__all__ = [
    "DEFAULT_FPS",
    "MAX_FPS",
    "MIN_FPS",
    "VIDEO_THUMB",
    "NoFramesError",
    "encode_video",
    "episode_video_frames",
    "render_video",
    "write_video",
]
