"""The board-concepts tower's placed-top reader: a second height reader, trained on the
pieces at their goal in collected current and goal frames against their goal tops,
that reads the concepts' top of the pieces read in their place while every other
concept reads as before; resumable by epoch."""

from __future__ import annotations

import json

import pytest
import torch

from services.common.actions import COLORS
from services.common.training_log import read_metrics
from services.vlm_server.model import TinyLlavaSpec, VLMPolicy
from services.vlm_server.perception import frame_concepts
from services.vlm_server.placed_tops import (
    PlacedTopCases,
    PlacedTopPretraining,
    placed_top_scores,
    train_placed_top_reader,
)
from services.vlm_server.vision import CONCEPT_FACTS, CONCEPT_TOP_RANGE, CONCEPTS
from tests.fixtures import TINY_CONCEPTS, save_tiny_vlm


def _frames(root, count: int) -> list[str]:
    rows = json.loads((root / "data" / "llava.json").read_text())
    paths = [str(root / "data" / r["image"][k]) for r in rows if r["kind"] == "propose" for k in (0, 1)]
    return paths[:count]


def _pixels(policy, paths):
    from services.vlm_server.train import _image

    return policy.processor.image_processor([_image(p) for p in paths], return_tensors="pt")["pixel_values"]


def test_a_new_reader_is_a_copy_of_the_height_reader_and_reads_only_the_top(collected_boards):
    policy = VLMPolicy.load(collected_boards / "concepts")
    tower = policy.model.model.vision_tower.eval()
    pixels = _pixels(policy, _frames(collected_boards, 8))
    k = len(COLORS)
    truth = torch.stack([frame_concepts(p) for p in _frames(collected_boards, 8)])
    with torch.no_grad():
        tower.height_reader.net[-1].bias.add_(2.0)  # tops of about 2 voxels, not clamped away
        before = tower.read_concepts(pixels, truth, ["present", "at_goal"])
        tower.add_placed_top_reader(tower.config.height_channels)
        window, board = tower.board_masks(pixels.float())
        height, in_window = tower.piece_tops(window, board)
        readable = torch.ones_like(in_window, dtype=torch.bool)
        copied = tower.placed_tops(window, board, readable)
        tower.placed_top_reader.net[-1].bias.add_(1.0)  # now it reads a quarter voxel higher
        after = tower.read_concepts(pixels, truth, ["present", "at_goal"])
        moved = tower.placed_tops(window, board, readable)
    # a copy (its coordinate inputs at zero) reads what the first reads
    assert torch.allclose(copied * in_window, height, atol=1e-4)
    top = CONCEPTS.index("top")
    others = [j for j in range(len(CONCEPTS)) if j != top]
    assert torch.equal(after[..., others], before[..., others])  # only the top column moves
    placed = ((truth[:, :k, CONCEPTS.index("present")] > 0.5) & (truth[:, :k, CONCEPT_FACTS.index("at_goal")] > 0.5)
              & (in_window > 0.5))
    assert placed.any() and not placed.all()
    expected = moved.clamp(min=0) / CONCEPT_TOP_RANGE * placed
    assert torch.allclose(after[:, :k, top], expected, atol=1e-6)  # the pieces read in place, from the new reader
    assert not torch.allclose(after[:, :k, top], before[:, :k, top], atol=1e-3)
    with pytest.raises(ValueError, match="width must be >= 1"):
        tower.add_placed_top_reader(0)


def test_the_scores_count_what_the_planner_gets():
    cases = PlacedTopCases(
        windows=torch.zeros(2, 3, 4, 4, dtype=torch.uint8), masks=torch.zeros(2, len(COLORS), 4, 4, dtype=torch.uint8),
        befores=[{("red", "blue"): True, ("blue", "red"): False}] * 2,
        cases=torch.tensor([[0, COLORS.index("red")], [0, COLORS.index("blue")], [1, COLORS.index("red")],
                            [1, COLORS.index("blue")]]),
        tops=torch.tensor([2.0, 3.0, 2.0, 5.0]), goal_frame=torch.tensor([False, False, True, True]), hidden=1)
    scores = placed_top_scores(torch.tensor([2.2, 3.9, 6.0, 5.0]), cases)
    current, goal = scores["current"], scores["goal"]
    assert (scores["cases"], scores["hidden"], current["cases"], goal["cases"]) == (4, 1, 2, 2)
    assert current["top_error_voxels"] == pytest.approx(0.55) and current["within_half_voxel"] == 0.5
    assert goal["top_error_voxels"] == pytest.approx(2.0) and goal["within_half_voxel"] == 0.5
    assert (current["related_pairs"], current["order_on_related_pairs"]) == (2, 1.0)  # both orders of the pair
    assert (goal["related_pairs"], goal["order_on_related_pairs"]) == (2, 0.0)  # red first, read higher


def test_the_reader_trains_resumes_and_is_saved_with_the_checkpoint(collected_boards, tmp_path):
    from orchestrator.cli import main

    data, init = str(collected_boards / "data"), str(collected_boards / "concepts")
    out = tmp_path / "placed"
    assert main(["pretrain-placed-tops", "--data", data, "--held-out-data", data, "--held-out-from", "4", "--init",
                 init, "--out", str(out), "--states", "30", "--held-out-states", "10", "--epochs", "1",
                 "--batch-size", "16", "--threads", "1", "--quiet"]) == 0
    record = json.loads((out / "placed_tops_record.json").read_text())
    rows = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in rows if "loss" in r] == list(range(1, -(-record["train_cases"] // 16) + 1))
    assert record["settings"]["grown"] and len(record["history"]) == 1
    for scores in (record["before"], record["final"]):
        assert scores["cases"] == record["held_out_cases"]
        assert scores["current"]["cases"] + scores["goal"]["cases"] == scores["cases"]
        assert scores["current"]["cases"] and scores["goal"]["cases"]
    policy = VLMPolicy.load(out)
    tower = policy.model.model.vision_tower.eval()
    assert tower.config.placed_top_channels == tower.config.height_channels
    trained = {k: v.clone() for k, v in tower.placed_top_reader.state_dict().items()}
    assert any(not torch.equal(v, tower.height_reader.state_dict()[k]) for k, v in trained.items())
    settings = PlacedTopPretraining([data], data, states=30, held_out_states=10, epochs=1, batch_size=16,
                                    held_out_from=4)
    again = train_placed_top_reader(tower, policy.processor, settings, out / "resume", progress=False)
    assert again["history"] == record["history"]  # a finished epoch is not trained again
    # the resume point's float32 weights, the checkpoint's rounded to its dtype: equal to that rounding
    assert all(torch.allclose(v.float(), tower.placed_top_reader.state_dict()[k].float(), rtol=2e-3, atol=1e-5)
               for k, v in trained.items())

    heights = TinyLlavaSpec(**{**TINY_CONCEPTS.__dict__, "vision": "board-heights"})
    save_tiny_vlm(tmp_path / "h", "test", spec=heights)
    with pytest.raises(SystemExit, match="pretrain-placed-tops: the placed-top reader is part of a board-concepts"):
        main(["pretrain-placed-tops", "--data", data, "--held-out-data", data, "--held-out-from", "4", "--init",
              str(tmp_path / "h"), "--out", str(tmp_path / "bad"), "--quiet"])
