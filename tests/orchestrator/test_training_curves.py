"""``reflectvlm plot-training``: the curves of a training output directory, or one per
iteration of a DAgger run, drawn from the metrics.jsonl the trainers write; a
directory without any is an error that says where it looked."""

from __future__ import annotations

import io
from pathlib import Path

import pytest
from PIL import Image

from orchestrator.cli import main
from orchestrator.training_curves import _eval_panel, curves, find_metrics, plot_training, smoothed
from services.common.training_log import TrainingLog, read_metrics

PANEL_HEIGHT = 340  # pixels a row of two panels takes (3.4 in at 100 dpi)


def write_training(out: Path, steps: int = 30, scale: float = 1.0, evals: bool = True) -> Path:
    """A trainer's metrics.jsonl, through the trainers' own writer."""
    log = TrainingLog(out, "vlm").open(total_steps=steps)
    for step in range(1, steps + 1):
        log.step(step, scale * 2.0 / step, {"lm": 1e-3 * min(1, step / 5), "tower": 5e-4})
        if evals and step % 10 == 0:
            log.eval(step, {"accuracy": step / 40, "exact_match": step / 50, "states": 8,
                            "by_verb": {"insert": {"accuracy": 0.5}}})
    log.close()
    return out


def png_size(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    with Image.open(io.BytesIO(data)) as image:
        image.verify()
    with Image.open(io.BytesIO(data)) as image:
        return image.size


def test_a_trainers_directory_gives_loss_learning_rate_and_a_panel_per_held_out_measure(tmp_path, capsys):
    run = write_training(tmp_path / "vlm")
    assert main(["plot-training", str(run)]) == 0
    assert capsys.readouterr().out.strip() == f"wrote {run / 'training.png'}"
    width, height = png_size((run / "training.png").read_bytes())
    # loss, lr; accuracy (all and by_verb/insert as two lines), exact_match
    assert height == 2 * PANEL_HEIGHT and width > 1000
    assert png_size(plot_training(write_training(tmp_path / "plain", evals=False)))[1] == PANEL_HEIGHT

    tags = curves(read_metrics(run / "metrics.jsonl"))
    assert tags["loss"][0] == list(range(1, 31)) and tags["loss"][1][1] == pytest.approx(1.0)
    assert tags["lr/tower"][1] == pytest.approx([5e-4] * 30)
    assert tags["eval/accuracy"] == ([10, 20, 30], pytest.approx([0.25, 0.5, 0.75]))
    assert "eval/states" not in tags  # a count: no curve
    assert smoothed([1.0, 3.0, 5.0, 7.0], 2) == pytest.approx([1.0, 2.0, 4.0, 6.0])


def test_a_dagger_run_gives_one_labelled_curve_per_iteration(tmp_path):
    run = tmp_path / "dagger"
    for k in (1, 2, 10):
        write_training(run / f"iter_{k}" / "checkpoint", steps=12, scale=k)
    (run / "iter_3" / "rollouts").mkdir(parents=True)  # an iteration not trained yet: no curve
    found = find_metrics(run)
    assert [label for label, _ in found] == ["iter 1", "iter 2", "iter 10"]
    assert [path for _, path in found] == [run / f"iter_{k}" / "checkpoint" / "metrics.jsonl" for k in (1, 2, 10)]
    out = tmp_path / "pictures" / "dagger.png"
    assert main(["plot-training", str(run), "--out", str(out)]) == 0
    assert png_size(out.read_bytes())[1] == 2 * PANEL_HEIGHT and not (run / "training.png").exists()
    assert find_metrics(run / "iter_2" / "checkpoint") == [("checkpoint", run / "iter_2" / "checkpoint" /
                                                           "metrics.jsonl")]


def test_a_directory_without_curves_says_what_it_looked_for(tmp_path):
    (tmp_path / "empty" / "sub").mkdir(parents=True)
    assert find_metrics(tmp_path / "empty") == []
    with pytest.raises(SystemExit, match=r"plot-training: no training curves in .*empty: looked for "
                                         r".*empty/metrics\.jsonl, .*empty/\*/metrics\.jsonl"):
        main(["plot-training", str(tmp_path / "empty")])
    with pytest.raises(SystemExit, match="not a directory"):
        main(["plot-training", str(tmp_path / "nowhere")])


def test_a_measure_is_one_panel_and_its_breakdowns_and_phases_its_lines():
    assert _eval_panel("eval/accuracy") == ("accuracy", "all")
    assert _eval_panel("eval/by_verb/pick up/accuracy") == ("accuracy", "by_verb/pick up")
    assert _eval_panel("unet/eval/held_out_loss") == ("held_out_loss", "unet")
    assert _eval_panel("eval/imagined/changed_psnr") == ("changed_psnr", "imagined")
