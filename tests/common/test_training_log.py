"""The trainers' one writer of training curves: rows flushed a line into
OUT/metrics.jsonl, a resumed run keeping the rows before its resume point and
dropping the rest, a torn last line passed over, the same scalars in TensorBoard."""

from __future__ import annotations

import json

import pytest

from services.common.training_log import (
    METRICS_FILE,
    REPORTERS,
    TENSORBOARD_DIR,
    TrainingLog,
    read_metrics,
    reporter_names,
    scalars,
)


def step_rows(rows: list[dict]) -> list[dict]:
    return [r for r in rows if "loss" in r]


def test_each_row_is_a_whole_line_on_disk_as_soon_as_it_is_written(tmp_path):
    log = TrainingLog(tmp_path / "out", "vlm").open(total_steps=3, config={"lr": 1e-3})
    log.step(1, 0.75, {"lm": 2e-4, "tower": 4e-4})
    lines = (tmp_path / "out" / METRICS_FILE).read_text().splitlines()  # still open: flushed a line
    assert len(lines) == 2 and log.rows == 2
    start, first = (json.loads(line) for line in lines)
    assert start["event"] == "start" and start["trainer"] == "vlm" and start["total_steps"] == 3
    assert start["config"] == {"lr": 1e-3}
    assert first["step"] == 1 and first["loss"] == pytest.approx(0.75)
    assert first["lr"] == pytest.approx({"lm": 2e-4, "tower": 4e-4}) and first["elapsed_s"] >= 0
    log.step(2, 0.5, 1e-3, phase="unet")
    log.eval(2, {"accuracy": 0.81, "states": 40})
    log.close()
    rows = read_metrics(tmp_path / "out" / METRICS_FILE)
    assert [r.get("step") for r in rows] == [None, 1, 2, 2]
    assert rows[2]["phase"] == "unet" and rows[2]["lr"] == pytest.approx(1e-3)
    assert rows[3]["eval"] == {"accuracy": pytest.approx(0.81), "states": 40}
    with pytest.raises(RuntimeError, match="open"):
        log.step(3, 0.1, 1e-3)


def test_a_resumed_run_keeps_the_rows_before_its_point_and_writes_each_step_once(tmp_path):
    out = tmp_path / "out"
    log = TrainingLog(out, "vlm").open(total_steps=6)
    point = None
    for step in range(1, 6):  # a resume point after step 3, then a crash after step 5
        log.step(step, 1.0 / step, 1e-3)
        if step == 3:
            point = log.rows
    with open(out / METRICS_FILE, "a") as f:
        f.write('{"step": 6, "loss": 0.1')  # killed mid-line
    assert [r["step"] for r in step_rows(read_metrics(out / METRICS_FILE))] == [1, 2, 3, 4, 5]  # torn line skipped

    again = TrainingLog(out, "vlm").open(point, total_steps=6)
    for step in range(4, 7):
        again.step(step, 2.0 / step, 1e-3)
    again.close()
    rows = read_metrics(out / METRICS_FILE)
    assert [r["step"] for r in step_rows(rows)] == [1, 2, 3, 4, 5, 6]
    assert [r["loss"] for r in step_rows(rows)] == pytest.approx([1, 1 / 2, 1 / 3, 2 / 4, 2 / 5, 2 / 6])
    resumed = [r for r in rows if r.get("event") == "resume"]
    assert len(resumed) == 1 and resumed[0]["from_step"] == 3 and rows[0]["event"] == "start"
    assert all(json.loads(line) for line in (out / METRICS_FILE).read_text().splitlines())  # no torn line left

    fresh = TrainingLog(out, "vlm").open(0)  # no resume point: a run afresh
    fresh.close()
    assert [r["event"] for r in read_metrics(out / METRICS_FILE)] == ["start"]


def test_scalars_name_loss_lr_and_nested_held_out_floats_under_the_rows_phase():
    assert scalars({"step": 3, "loss": 0.5, "lr": {"lm": 1e-4, "tower": 2e-4}}) == {
        "loss": 0.5, "lr/lm": 1e-4, "lr/tower": 2e-4}
    assert scalars({"step": 3, "phase": "unet", "loss": 0.5, "lr": 1e-3}) == {"unet/loss": 0.5, "unet/lr": 1e-3}
    row = {"step": 9, "eval": {"states": 40, "accuracy": 0.8, "by_verb": {"insert": {"accuracy": 0.5, "states": 4}},
                               "flag": True}}
    assert scalars(row) == {"eval/accuracy": 0.8, "eval/by_verb/insert/accuracy": 0.5}  # counts and flags: no curves
    assert scalars({"event": "start", "config": {"lr": 1e-3}}) == {}


def test_tensorboard_gets_the_same_scalars_and_hides_what_a_resumed_run_writes_again(tmp_path):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "out"
    log = TrainingLog(out, "vlm", ["tensorboard"]).open(total_steps=5)
    for step in range(1, 6):
        log.step(step, 1.0 / step, {"lm": 1e-3 * step, "tower": 0.0})
        if step == 3:
            point = log.rows
    log.close()
    again = TrainingLog(out, "vlm", ["tensorboard"]).open(point, total_steps=5)
    for step in (4, 5):
        again.step(step, 10.0 * step, {"lm": 1e-3 * step, "tower": 0.0})
    again.eval(5, {"accuracy": 0.75, "states": 8})
    again.close()

    events = EventAccumulator(str(out / TENSORBOARD_DIR))
    events.Reload()
    assert {"loss", "lr/lm", "lr/tower", "eval/accuracy"} <= set(events.Tags()["scalars"])
    loss = events.Scalars("loss")
    assert [e.step for e in loss] == [1, 2, 3, 4, 5]  # the first session's steps 4 and 5 purged
    assert [e.value for e in loss] == pytest.approx([1, 1 / 2, 1 / 3, 40, 50])
    assert [e.value for e in events.Scalars("lr/lm")] == pytest.approx([1e-3, 2e-3, 3e-3, 4e-3, 5e-3])
    assert [(e.step, e.value) for e in events.Scalars("eval/accuracy")] == [(5, pytest.approx(0.75))]


def test_an_unknown_reporter_says_which_there_are_and_no_output_writes_nothing(tmp_path):
    with pytest.raises(ValueError, match=r"among tensorboard .*always written\), got \['wandb'\]"):
        TrainingLog(tmp_path, "vlm", ["tensorboard", "wandb"])
    assert reporter_names(["tensorboard", "tensorboard"]) == ("tensorboard",) and "tensorboard" in REPORTERS
    nowhere = TrainingLog(None, "test").open(total_steps=2)
    nowhere.step(1, 0.5, 1e-3)
    nowhere.close()
    assert nowhere.rows == 0 and list(tmp_path.iterdir()) == []
