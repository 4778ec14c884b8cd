"""The board-concepts tower's upright reader: crops around a piece at full resolution,
trained on collected frames against each piece's recorded facts, read into the
concepts of the pieces off their goal, resumable by epoch, grafted with the readers."""

from __future__ import annotations

import json

import pytest
import torch

from services.common.actions import COLORS
from services.common.training_log import read_metrics
from services.vlm_server.model import TinyLlavaSpec, VLMPolicy, build_tiny_model, build_tokenizer
from services.vlm_server.upright import UprightPretraining, train_upright_reader
from services.vlm_server.vision import CONCEPT_FACTS, CONCEPTS, NUM_CLASSES
from tests.fixtures import TINY_CONCEPTS, save_tiny_vlm


def test_a_crop_is_centred_on_the_colours_pixels_and_zero_beyond_the_frame():
    tower = build_tiny_model(TINY_CONCEPTS, build_tokenizer(), seed=0).model.vision_tower.eval()
    tower.add_upright_reader(8, 16)
    pixels = torch.rand(2, 3, 112, 112, generator=torch.Generator().manual_seed(0))
    masks = torch.zeros(2, NUM_CLASSES, 56, 56)  # at mask_pool 2
    masks[0, 3, 20:24, 30:34] = 1.0  # centre (22, 32) at half resolution: (44, 64) in the frame
    masks[1, 5, 0:2, 0:2] = 1.0  # in the corner: the crop runs off the frame
    with torch.no_grad():
        crops = tower.piece_crops(pixels, masks, torch.tensor([0, 1]), torch.tensor([3, 5]))
    assert crops.shape == (2, 4, 16, 16)
    assert torch.equal(crops[0, :3], pixels[0, :, 36:52, 56:72])
    assert (crops[1, :3, :6, :6] == 0).all() and torch.equal(crops[1, :3, 6:, 6:], pixels[1, :, :10, :10])
    assert crops[:, 3].min() >= 0 and crops[:, 3].max() <= 1  # the colour's mask, read again
    with pytest.raises(ValueError, match="upright_crop a multiple of 4"):
        type(tower.config)(**{**tower.config.to_dict(), "upright_channels": 8, "upright_crop": 18})


def test_the_reader_trains_resumes_and_reads_upright_of_the_pieces_off_the_goal(collected_boards, tmp_path):
    from orchestrator.cli import main

    data, init = str(collected_boards / "data"), str(collected_boards / "concepts")
    out = tmp_path / "upright"
    assert main(["pretrain-upright", "--data", data, "--held-out-data", data, "--held-out-from", "4", "--init", init,
                 "--out", str(out), "--states", "30", "--held-out-states", "10", "--epochs", "1", "--batch-size",
                 "16", "--channels", "8", "--crop", "32", "--threads", "1", "--quiet",
                 "--report-to", "tensorboard"]) == 0
    record = json.loads((out / "upright_record.json").read_text())
    rows = read_metrics(out / "metrics.jsonl")
    assert [r["step"] for r in rows if "loss" in r] == list(range(1, -(-record["train_pieces"] // 16) + 1))
    assert [r["eval"]["accuracy"] for r in rows if "eval" in r] == [record["final"]["accuracy"]]
    assert list((out / "tensorboard").glob("events.out.tfevents.*"))
    assert record["settings"]["grown"] and record["train_pieces"] > 0 and len(record["history"]) == 1
    final = record["final"]
    assert final["upright"]["cases"] + final["lying"]["cases"] == final["pieces"] == record["held_out_pieces"]
    assert final["held"]["cases"] + final["elsewhere"]["cases"] == final["pieces"]
    policy = VLMPolicy.load(out)
    tower = policy.model.model.vision_tower.eval()
    assert (tower.config.upright_channels, tower.config.upright_crop) == (8, 32)
    settings = UprightPretraining([data], data, states=30, held_out_states=10, epochs=1, batch_size=16, channels=8,
                                  crop=32, held_out_from=4)
    again = train_upright_reader(tower, policy.processor, settings, out / "resume", progress=False)
    assert again["history"] == record["history"]  # a finished epoch is not trained again

    # the read concepts take upright from the reader for every piece read off its goal (here the
    # presence and at_goal are the true ones: the tiny tower's head reads nothing), from the head elsewhere
    from services.vlm_server.perception import frame_concepts
    from services.vlm_server.train import _image

    rows = json.loads((collected_boards / "data" / "llava.json").read_text())
    frames = [str(collected_boards / "data" / r["image"][1]) for r in rows if r["kind"] == "propose"][:6]
    pixels = policy.processor.image_processor([_image(p) for p in frames], return_tensors="pt")["pixel_values"]
    truth = torch.stack([frame_concepts(p) for p in frames])
    with torch.no_grad():
        read = tower.read_concepts(pixels, truth, ["present", "at_goal"])
        slots, features, (*_, masks) = tower._slot_inputs_and_tops(pixels)
        head = torch.sigmoid(tower.concept_head(tower._tokens_of(slots, features)[:, : len(COLORS)]).float())
        present = truth[:, : len(COLORS), CONCEPTS.index("present")] > 0.5
        off_goal = present & (truth[:, : len(COLORS), CONCEPTS.index("at_goal")] < 0.5)
        r, c = off_goal.nonzero(as_tuple=True)
        expected = torch.sigmoid(tower.upright_reader(tower.piece_crops(pixels.float(), masks, r, c)))
    upright = CONCEPTS.index("upright")
    assert len(r) and torch.allclose(read[r, c, upright], expected, atol=1e-5)
    on_goal = present & ~off_goal
    assert on_goal.any() and torch.allclose(read[:, : len(COLORS), upright][on_goal],
                                            head[..., CONCEPT_FACTS.index("upright")][on_goal], atol=1e-5)
    assert tower.piece_crops(pixels.float(), masks, r[:0], c[:0]).shape == (0, 4, 32, 32)

    with pytest.raises(SystemExit, match="pretrain-upright: the upright reader is part of a board-concepts tower"):
        heights = TinyLlavaSpec(**{**TINY_CONCEPTS.__dict__, "vision": "board-heights"})
        save_tiny_vlm(tmp_path / "h", "test", spec=heights)
        main(["pretrain-upright", "--data", data, "--held-out-data", data, "--held-out-from", "4", "--init",
              str(tmp_path / "h"), "--out", str(tmp_path / "bad"), "--quiet"])
