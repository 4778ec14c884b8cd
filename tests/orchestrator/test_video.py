"""Episode videos: the frames (pure, a synthetic record), the MP4 read back with
imageio, and a real short evaluation with ``--video``."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import imageio.v2 as imageio  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from orchestrator.cli import main  # noqa: E402
from orchestrator.episode import DirectoryFrames  # noqa: E402
from orchestrator.evaluate import evaluate, load_results, video_path, write_episode_video  # noqa: E402
from orchestrator.filmstrip import FUTURE_BORDER, GOAL_BORDER, step_labels  # noqa: E402
from orchestrator.planners import create_planner  # noqa: E402
from orchestrator.video import (  # noqa: E402
    NoFramesError,
    encode_video,
    episode_video_frames,
    render_video,
    write_video,
)
from services.sim_worker.simulator import Simulator  # noqa: E402
from tests.orchestrator.test_filmstrip import make_record, mask, write_frames  # noqa: E402


def read_back(path) -> tuple[list[np.ndarray], dict]:
    reader = imageio.get_reader(path, format="FFMPEG")
    try:
        return [frame for frame in reader], reader.get_meta_data()
    finally:
        reader.close()


def orange(frame: np.ndarray) -> int:
    """Pixels of the "not executed" caption colour (200, 90, 0), antialiased."""
    r, g, b = (frame[..., i].astype(int) for i in range(3))
    return int(((r > 150) & (r - g > 60) & (b < 80)).sum())


# --------------------------------------------------------------------------- frames (pure)


def test_one_frame_per_step_and_the_final_one_all_one_even_size(tmp_path) -> None:
    record = make_record(3)
    frames = episode_video_frames(record, write_frames(tmp_path, 3))
    assert len(frames) == 3 + 1
    height, width, channels = frames[0].shape
    assert channels == 3 and height % 16 == 0 and width % 16 == 0
    assert all(f.shape == frames[0].shape and f.dtype == np.uint8 for f in frames)
    assert not mask(frames[0], FUTURE_BORDER).any()  # nothing imagined: goal and observation only
    assert mask(frames[0], GOAL_BORDER).sum() > 4 * 200
    imagined = episode_video_frames(make_record(3, imagined=True), write_frames(tmp_path / "i", 3, imagined=True))
    assert imagined[0].shape[0] == height and imagined[0].shape[1] > width  # a third panel


def test_the_future_panel_is_blank_where_nothing_was_imagined_and_the_size_stays(tmp_path) -> None:
    record = make_record(3, imagined=True)
    record["steps"][2]["imagined"] = False
    frames = episode_video_frames(record, write_frames(tmp_path, 3, imagined=True))
    assert len({f.shape for f in frames}) == 1
    assert mask(frames[0], FUTURE_BORDER).sum() > 4 * 200
    assert (frames[0] == (120, 120, 160)).all(axis=-1).any()  # the imagined image itself
    assert not mask(frames[2], FUTURE_BORDER).any() and not mask(frames[3], FUTURE_BORDER).any()
    assert mask(frames[2], (240, 240, 240)).sum() > 200 * 200  # the blank panel


def test_captions_say_the_step_the_refusal_and_the_revision(tmp_path) -> None:
    record = make_record(3)
    first, second = (step_labels(s, i, prefix="step ") for i, s in enumerate(record["steps"][:2]))
    assert [label.text for label in first] == ["step 0: pick up red", "revised from: pick up purple"]
    assert first[1].struck_from == "revised from: "
    assert [label.text for label in second] == ["step 1: insert red (not executed)", "refused: the hand is empty"]
    frames = episode_video_frames(record, write_frames(tmp_path, 3))
    assert orange(frames[1]) > 50 and orange(frames[0]) == orange(frames[2]) == 0  # the refused step only


def test_no_frames_kept_is_a_clear_error(tmp_path) -> None:
    record = make_record(2)
    for source in (None, DirectoryFrames(tmp_path / "nothing")):
        with pytest.raises(NoFramesError, match="no frames.*goal"):
            episode_video_frames(record, source)
    bare = DirectoryFrames(tmp_path / "goal-only")  # the goal alone: the rest are placeholders
    bare.put("goal", write_frames(tmp_path / "w", 0).get("goal"))
    assert len(episode_video_frames(record, bare)) == 3


# --------------------------------------------------------------------------- encoding


def test_the_mp4_is_h264_yuv420p_and_reads_back_frame_for_frame(tmp_path) -> None:
    frames = episode_video_frames(make_record(4, imagined=True), write_frames(tmp_path, 4, imagined=True))
    path = write_video(tmp_path / "out" / "episode.mp4", frames, fps=2.0)
    got, meta = read_back(path)
    assert len(got) == len(frames) == 5
    assert got[0].shape == frames[0].shape
    assert meta["codec"] == "h264" and meta["pix_fmt"].startswith("yuv420p") and meta["fps"] == 2.0
    assert abs(meta["duration"] - 2.5) < 0.05
    assert np.abs(got[0].astype(int) - frames[0].astype(int)).mean() < 4  # lossy, but the same picture
    assert [p.name for p in path.parent.iterdir()] == ["episode.mp4"]  # no temporary file left
    assert path.read_bytes()[4:8] == b"ftyp"
    assert b"moov" in path.read_bytes()[:4096]  # +faststart: playable before it has all downloaded
    assert encode_video(frames, 2.0)[4:8] == b"ftyp"


def test_bad_frames_or_fps_are_refused_and_leave_nothing(tmp_path) -> None:
    good = [np.zeros((32, 48, 3), np.uint8)]
    cases = [([], 1.0, "at least one frame"), (good, 0.0, "fps"), (good, 100.0, "fps"),
             ([np.zeros((30, 48, 3), np.uint8)], 1.0, "multiples of 16"),
             ([good[0], np.zeros((48, 48, 3), np.uint8)], 1.0, "size of frame 0"),
             ([np.zeros((32, 48), np.uint8)], 1.0, r"\(height, width, 3\) uint8")]
    for frames, fps, message in cases:
        with pytest.raises(ValueError, match=message):
            write_video(tmp_path / "bad.mp4", frames, fps)
    assert list(tmp_path.iterdir()) == []


def test_render_video_of_a_record_with_no_frames_raises(tmp_path) -> None:
    with pytest.raises(NoFramesError):
        render_video(make_record(1), DirectoryFrames(tmp_path))


# --------------------------------------------------------------------------- a real evaluation


def test_an_evaluation_with_video_writes_one_beside_each_filmstrip(tmp_path) -> None:
    sim = Simulator()
    try:
        evaluate(["expert"], [3, 5], [0], lambda mode: create_planner(mode, sim=sim, seed=0), lambda: sim,
                 tmp_path, progress=False, filmstrips=1, video=True, video_fps=2.0)
    finally:
        sim.close()
    rows = {row["task"]["seed"]: row for row in load_results(tmp_path).values()}
    path = video_path(tmp_path, "expert", 3, 0)
    assert path == tmp_path / "filmstrips" / "expert" / "3_0.mp4" and path.with_suffix(".png").exists()
    got, meta = read_back(path)
    assert len(got) == rows[3]["num_steps"] + 1 and meta["codec"] == "h264" and meta["fps"] == 2.0
    assert got[0].shape[0] % 16 == 0 and got[0].shape[1] % 16 == 0
    assert not video_path(tmp_path, "expert", 5, 0).exists()  # task 5's frames were not kept
    with pytest.raises(NoFramesError, match=r"expert task 5 init seed 0.*--filmstrips"):
        write_episode_video(tmp_path, rows[5])
    again = write_episode_video(tmp_path, rows[3], fps=1.0)  # written again from the kept frames
    assert again == path and read_back(path)[1]["fps"] == 1.0


def test_cli_eval_video(tmp_path, capsys) -> None:
    out = tmp_path / "run"
    assert main(["eval", "--mode", "expert", "--tasks", "seeds:3-3", "--in-process", "--concurrency", "1",
                 "--filmstrips", "1", "--video", "--video-fps", "1", "--out", str(out), "--quiet"]) == 0
    row = json.loads((out / "results.jsonl").read_text().splitlines()[0])
    got, meta = read_back(out / "filmstrips" / "expert" / "3_0.mp4")
    assert len(got) == row["num_steps"] + 1 and meta["codec"] == "h264"
    with pytest.raises(SystemExit, match="--video .*--filmstrips N"):
        main(["eval", "--mode", "expert", "--tasks", "seeds:3-3", "--in-process", "--filmstrips", "0", "--video",
              "--out", str(tmp_path / "none")])
    with pytest.raises(SystemExit, match="--video-fps"):
        main(["eval", "--mode", "expert", "--tasks", "seeds:3-3", "--in-process", "--video", "--video-fps", "0",
              "--out", str(tmp_path / "none")])
