"""The filmstrip renderer: a synthetic record, frames as PNG files in tmp_path."""

from __future__ import annotations

import io

import numpy as np
import pytest
from PIL import Image

from orchestrator.episode import DirectoryFrames, EpisodeRecord, StepRecord, future_frame, obs_frame
from orchestrator.filmstrip import FUTURE_BORDER, GOAL_BORDER, THUMB, render_filmstrip
from services.common.images import encode_image, png_size


def flat(value: int, side: int = 64) -> np.ndarray:
    """A flat blue-grey image (no pure green or red, so borders are easy to find)."""
    return np.full((side, side, 3), (value, value, min(255, value + 40)), dtype=np.uint8)


def make_record(n_steps: int, imagined: bool = False, success: bool = True) -> dict:
    steps = []
    for i in range(n_steps):
        steps.append(StepRecord(
            index=i,
            action="pick up red" if i % 2 == 0 else "insert red",
            executed=i != 1,
            reason=None if i != 1 else "the hand is empty",
            proposed="pick up purple" if i == 0 else None,
            plan=["pick up red", "insert red"] if imagined else [],
            imagined=imagined,
        ))
    return EpisodeRecord(mode="reflect-sim" if imagined else "propose", task={"seed": 7}, init_seed=3,
                         status="completed", success=success, steps=steps, colors=["red", "purple"]).to_json()


def write_frames(root, n_steps: int, imagined: bool = False) -> DirectoryFrames:
    frames = DirectoryFrames(root)
    frames.put("goal", encode_image(flat(200)))
    for i in range(n_steps + 1):
        frames.put(obs_frame(i), encode_image(flat(40 + 10 * i)))
    if imagined:
        for i in range(n_steps):
            frames.put(future_frame(i), encode_image(flat(120)))
    return frames


def pixels(png: bytes) -> np.ndarray:
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def mask(arr: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    return np.all(arr == np.array(color, dtype=np.uint8), axis=-1)


def test_size_grows_with_steps_and_wraps_into_rows(tmp_path) -> None:
    sizes = {}
    for n in (1, 3, 20):
        frames = write_frames(tmp_path / str(n), n)
        sizes[n] = png_size(render_filmstrip(make_record(n), frames, columns=8))
    assert sizes[1][0] < sizes[3][0]  # more cells in the one row
    assert sizes[3][1] == sizes[1][1]
    assert sizes[20][0] >= sizes[3][0] and sizes[20][1] > sizes[3][1]  # 22 cells: three rows of 8
    narrow = png_size(render_filmstrip(make_record(20), write_frames(tmp_path / "n", 20), columns=4))
    assert narrow[0] < sizes[20][0] and narrow[1] > sizes[20][1]


def test_goal_tile_has_a_green_border_and_no_red_without_imagination(tmp_path) -> None:
    arr = pixels(render_filmstrip(make_record(2), write_frames(tmp_path, 2)))
    green = mask(arr, GOAL_BORDER)
    ys, xs = np.nonzero(green)
    assert len(xs) > 4 * THUMB  # a frame around the goal image, not a stray pixel
    side = xs.max() - xs.min() + 1
    assert side == ys.max() - ys.min() + 1 >= THUMB  # square, around a thumbnail
    assert xs.min() < side  # the first cell, at the left
    inside = arr[ys.min() + 10, xs.min() + 10]
    assert tuple(inside) == (200, 200, 240)  # the goal image itself is inside the border
    assert not mask(arr, FUTURE_BORDER).any()


def test_imagined_future_has_a_red_border(tmp_path) -> None:
    arr = pixels(render_filmstrip(make_record(2, imagined=True), write_frames(tmp_path, 2, imagined=True)))
    red = mask(arr, FUTURE_BORDER)
    assert red.sum() > 2 * 4 * THUMB  # two futures, each framed
    green_xs = np.nonzero(mask(arr, GOAL_BORDER))[1]
    assert np.nonzero(red)[1].min() > green_xs.max()  # right of the goal
    assert (arr == (120, 120, 160)).all(axis=-1).any()  # the future image is drawn


def test_missing_frames_are_placeholders_not_errors(tmp_path) -> None:
    record = make_record(3, imagined=True)
    empty = DirectoryFrames(tmp_path / "nothing")
    png = render_filmstrip(record, empty)
    assert png_size(png) == png_size(render_filmstrip(record, write_frames(tmp_path / "all", 3, imagined=True)))
    arr = pixels(png)
    assert mask(arr, (200, 200, 200)).sum() > 5 * THUMB * THUMB // 2  # grey placeholders
    assert mask(arr, GOAL_BORDER).any() and mask(arr, FUTURE_BORDER).any()  # borders still drawn
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "goal.png").write_bytes(b"\x89PNG\r\n\x1a\nnot really")
    render_filmstrip(record, DirectoryFrames(tmp_path / "bad"))  # a corrupt frame is a placeholder too
    render_filmstrip(record, None)


def test_deterministic_and_lenient_about_the_record(tmp_path) -> None:
    frames = write_frames(tmp_path, 4, imagined=True)
    record = make_record(4, imagined=True)
    assert render_filmstrip(record, frames) == render_filmstrip(dict(record), frames)
    long = dict(record, steps=[dict(record["steps"][0], action="x" * 200, executed=False,
                                    reason="unparsable answer: " + "y" * 300)])
    render_filmstrip(long, frames)  # long text is cut to the cell
    render_filmstrip({"mode": "random", "steps": []}, frames)  # a bare record
    render_filmstrip(dict(record, status="running"), frames, columns=1)
    with pytest.raises(ValueError, match="columns"):
        render_filmstrip(record, frames, columns=0)
