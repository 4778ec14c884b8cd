"""The colour-slot vision tower: registered with transformers' Auto classes, one token
per palette colour plus global tokens, a pixel classifier that starts from the
scene's palette, and a round trip through save_pretrained / from_pretrained."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.common.actions import COLORS
from services.vlm_server import prompts
from services.vlm_server.model import (
    ScoreRequest,
    TinyLlavaSpec,
    VLMPolicy,
    build_processor,
    build_tiny_model,
    build_tokenizer,
    candidates_for,
)
from services.vlm_server.vision import (
    CLASS_NAMES,
    CLASS_RGB,
    NUM_CLASSES,
    ColorSlotVisionConfig,
    ColorSlotVisionModel,
    pretrain_pixel_classifier,
)

SPEC = TinyLlavaSpec(vision="color-slots", image_size=32, vision_hidden=32, vision_layers=1, text_hidden=32,
                     text_layers=1, text_heads=2)


def test_pixel_classifier_starts_from_the_palette_under_the_lights():
    tower = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16))
    assert pretrain_pixel_classifier(tower, steps=200) > 0.85
    # a flat patch of every colour, lit at 70 %: its mask is that colour's
    pixels = torch.tensor(CLASS_RGB).mul(0.7).view(NUM_CLASSES, 3, 1, 1).expand(NUM_CLASSES, 3, 8, 8)
    masks = tower.masks(pixels).mean((2, 3))
    assert (masks.argmax(1) == torch.arange(NUM_CLASSES)).float().mean() >= 0.8, masks.argmax(1)


def test_a_colour_patch_moves_its_own_slot_only():
    torch.manual_seed(0)
    tower = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16)).eval()
    pretrain_pixel_classifier(tower, steps=200)
    table = torch.tensor(CLASS_RGB[CLASS_NAMES.index("table")]).view(1, 3, 1, 1).expand(2, 3, 32, 32).clone()
    red = torch.tensor(CLASS_RGB[COLORS.index("red")]).view(3, 1, 1)
    table[0, :, 4:10, 4:10] = red
    table[1, :, 20:26, 14:20] = red  # the same red piece elsewhere
    with torch.no_grad():
        slots, _ = tower.slot_inputs(table)
    moved = (slots[0] - slots[1]).abs().sum(1)
    assert moved.argmax() == COLORS.index("red")
    assert moved[COLORS.index("red")] > 10 * moved[COLORS.index("blue")]


def test_tokens_per_image_match_the_processor_and_the_model_round_trips(tmp_path):
    tok = build_tokenizer()
    processor = build_processor(tok, SPEC)
    model = build_tiny_model(SPEC, tok, seed=1)
    tower = model.model.vision_tower
    assert isinstance(tower, ColorSlotVisionModel)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (32, 32, 3), dtype=np.uint8) for _ in range(2)]
    prompt = prompts.propose_prompt(["pick up red"], ["red", "blue"])
    inputs = processor(text=[prompt], images=[[_pil(im) for im in images]], return_tensors="pt")
    placeholders = int((inputs["input_ids"] == model.config.image_token_id).sum())
    assert placeholders == 2 * tower.config.num_tokens == 32
    assert float(inputs["pixel_values"].max()) <= 1.0 and float(inputs["pixel_values"].min()) >= 0.0
    policy = VLMPolicy(model, processor, "test")
    request = ScoreRequest(prompt, images, candidates_for(["red", "blue"]))
    before = dict(policy.score([request])[0])
    policy.save(tmp_path / "ckpt", dtype=torch.float32)
    loaded = VLMPolicy.load(tmp_path / "ckpt")
    assert isinstance(loaded.model.model.vision_tower, ColorSlotVisionModel)
    after = dict(loaded.score([request])[0])
    assert before.keys() == after.keys()
    assert max(abs(before[a] - after[a]) for a in before) < 1e-4


def test_unknown_tower_is_refused_with_the_registered_names():
    with pytest.raises(ValueError, match="clip, color-slots"):
        TinyLlavaSpec(vision="resnet")


def _pil(image):
    from PIL import Image

    return Image.fromarray(image)
