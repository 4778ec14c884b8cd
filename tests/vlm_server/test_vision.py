"""The colour-slot vision tower: registered with transformers' Auto classes, one token
per palette colour plus global tokens, a pixel classifier that starts from the
scene's palette, and a round trip through save_pretrained / from_pretrained."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.common.actions import COLORS
from services.vlm_server import prompts, vision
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


def test_the_board_window_holds_the_board_as_the_camera_sees_it():
    from services.sim_worker.assembly.scene import BOARD_CENTER, CAMERA_FOVY, CAMERA_POS, camera_xyaxes
    from services.vlm_server.vision import board_window

    x0, y0, x1, y1 = board_window(margin=0.0)
    assert 0 <= x0 < x1 <= 1 and 0 <= y0 < y1 <= 1
    assert (x1 - x0) * (y1 - y0) < 0.2  # a window: a fifth of the frame at most
    axes = camera_xyaxes()
    right, up = axes[:3], axes[3:]
    forward = np.cross(up, right)
    d = np.array([*BOARD_CENTER, 0.0]) - CAMERA_POS
    focal = 0.5 / np.tan(np.radians(CAMERA_FOVY / 2))
    u, v = 0.5 + focal * (d @ right) / (d @ forward), 0.5 - focal * (d @ up) / (d @ forward)
    assert x0 < u < x1 and y0 < v < y1
    wider = board_window(margin=0.05)
    assert wider[0] < x0 and wider[2] > x1


def test_board_statistics_see_what_lies_in_the_window_only():
    from services.vlm_server.vision import class_statistics

    box = [0.25, 0.25, 0.75, 0.75]
    torch.manual_seed(0)
    tower = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16, shade_bins=4,
                                                       board_box=box)).eval()
    pretrain_pixel_classifier(tower, steps=200)
    table = torch.tensor(CLASS_RGB[CLASS_NAMES.index("table")]).view(1, 3, 1, 1).expand(3, 3, 32, 32).clone()
    red = torch.tensor(CLASS_RGB[COLORS.index("red")]).view(3, 1, 1)
    table[1, :, 12:18, 12:18] = red  # in the window
    table[2, :, 0:6, 0:6] = red  # outside it
    with torch.no_grad():
        slots, _ = tower.slot_inputs(table)
    g = tower.config.occupancy_grid
    stats = 8 + 6 * 2 * 4 + g * g + 4 + 3  # class_statistics' width: the board's part comes last
    assert slots.shape[-1] == tower.config.conv_channels + 2 * stats
    board = slots[:, COLORS.index("red"), -stats:]
    assert (board[1] - board[0]).abs().sum() > 10 * (board[2] - board[0]).abs().sum()
    # the shade histogram: a class's pixels spread over the bins, in total 4 (its scale)
    masks = torch.zeros(1, 1, 4, 4)
    masks[0, 0, :2] = 1
    pixels = torch.zeros(1, 3, 4, 4)
    pixels[:, :, 0] = 1.0  # half the class bright, half dark
    out = class_statistics(masks, pixels, torch.zeros(1, 1, 2, 2), shade_bins=3)
    histogram = out[0, 0, -6:-3]
    assert torch.allclose(histogram, torch.tensor([2.0, 0.0, 2.0]), atol=1e-2)


def test_pair_statistics_tell_which_colour_borders_which_and_on_which_side():
    from services.vlm_server.vision import pair_offsets, pair_statistics

    # class 0 (bright) above class 1 (dark) in a 6x4 image: rows 0-2 and 3-5
    masks = torch.zeros(1, 2, 6, 4)
    masks[0, 0, :3], masks[0, 1, 3:] = 1, 1
    pixels = torch.zeros(1, 3, 6, 4)
    pixels[:, :, :3] = 1.0
    out = pair_statistics(masks, pixels, [1], shade_bins=2).view(2, 2, 2, 4)  # [a, bin of a, b, offset]
    offsets = pair_offsets([1])
    down, up = offsets.index((1, 0)), offsets.index((-1, 0))
    # a third of class 0's bright pixels have class 1 just below, none above; and the reverse
    assert out[0, 1, 1, down] == pytest.approx(4 / 3, rel=1e-2) and out[0, 1, 1, up] == 0
    assert out[1, 0, 0, up] == pytest.approx(4 / 3, rel=1e-2) and out[1, 0, 0, down] == 0
    assert out[0, 0].abs().sum() == 0  # class 0 has no dark pixels
    box = [0.25, 0.25, 0.75, 0.75]
    tower = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16, board_box=box,
                                                       pair_distances=(1, 3), pair_shade_bins=4))
    slots, _ = tower.slot_inputs(torch.rand(2, 3, 32, 32))
    assert slots.shape[-1] == tower.slot_mlp[0].in_features
    without = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16, board_box=box))
    assert tower.slot_mlp[0].in_features - without.slot_mlp[0].in_features == 4 * NUM_CLASSES * 8
    with pytest.raises(ValueError, match="pair_distances needs board_box"):
        ColorSlotVisionConfig(image_size=32, pair_distances=(1,))
    with pytest.raises(ValueError, match="positive pixel distances"):
        ColorSlotVisionConfig(image_size=32, board_box=[0.25, 0.25, 0.75, 0.75], pair_distances=(0,))


def test_older_colour_slot_checkpoints_keep_their_slot_features():
    """board_box and shade_bins are off by default: the first colour-slot checkpoints
    (results/vlm/colorslots-run*) see the same features as when they were trained."""
    torch.manual_seed(0)
    tower = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16)).eval()
    g, c = tower.config.occupancy_grid, tower.config.conv_channels
    assert tower.slot_mlp[0].in_features == 8 + 6 * 2 * 4 + g * g + c + 3


def test_a_trained_policy_gets_a_new_tower_and_keeps_its_language_model(tmp_path):
    from services.vlm_server.model import replace_vision_tower

    tok = build_tokenizer()
    model = build_tiny_model(SPEC, tok, seed=1)
    processor = build_processor(tok, SPEC)
    before = {n: p.clone() for n, p in model.named_parameters() if "language_model" in n or "projector" in n}
    wider = TinyLlavaSpec(vision="board-slots", image_size=112, vision_hidden=32, vision_layers=1, text_hidden=32,
                          text_layers=1, text_heads=2)
    model, processor = replace_vision_tower(model, processor, wider)
    tower = model.model.vision_tower
    assert tower.config.board_box is not None and tower.config.shade_bins > 0 and tower.config.image_size == 112
    assert processor.image_processor.crop_size["height"] == 112
    for name, value in before.items():
        assert torch.equal(model.get_parameter(name), value), name
    policy = VLMPolicy(model, processor, "test")
    policy.save(tmp_path / "ckpt", dtype=torch.float32)
    loaded = VLMPolicy.load(tmp_path / "ckpt")
    assert loaded.model.model.vision_tower.config.board_box == tower.config.board_box
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(2)]
    request = ScoreRequest(prompts.propose_prompt([], ["red", "blue"]), images, candidates_for(["red", "blue"]))
    ours, theirs = dict(policy.score([request])[0]), dict(loaded.score([request])[0])
    assert max(abs(ours[a] - theirs[a]) for a in ours) < 1e-4
    with pytest.raises(ValueError, match="projector takes vision features of width 32"):
        replace_vision_tower(model, processor, TinyLlavaSpec(vision="board-slots", image_size=112, vision_hidden=64))
    with pytest.raises(ValueError, match="multiple of 112"):
        replace_vision_tower(model, processor, TinyLlavaSpec(vision="board-slots", image_size=64, vision_hidden=32))


def test_a_grown_tower_keeps_every_score_until_training_moves_its_new_weights():
    from services.vlm_server.model import grow_vision_tower

    slots = TinyLlavaSpec(vision="board-slots", image_size=112, vision_hidden=32, vision_layers=1, text_hidden=32,
                          text_layers=1, text_heads=2)
    tok = build_tokenizer()
    model, processor = build_tiny_model(slots, tok, seed=1), build_processor(tok, slots)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (224, 224, 3), dtype=np.uint8) for _ in range(2)]
    request = ScoreRequest(prompts.propose_prompt([], ["red", "blue"]), images, candidates_for(["red", "blue"]))
    before = dict(VLMPolicy(model, processor, "test").score([request])[0])
    pairs = TinyLlavaSpec(**{**slots.__dict__, "vision": "board-pairs"})
    saved_window = [v + 1e-12 for v in model.model.vision_tower.config.board_box]  # as config.json may round it
    model.model.vision_tower.config.board_box = saved_window
    model, processor = grow_vision_tower(model, processor, pairs)
    assert model.model.vision_tower.config.pair_distances == [1, 3]
    assert model.model.vision_tower.config.board_box == saved_window  # the window it was trained on
    after = dict(VLMPolicy(model, processor, "test").score([request])[0])
    assert max(abs(before[a] - after[a]) for a in before) < 1e-5
    with torch.no_grad():  # the new inputs do reach the tokens once their weights move
        model.model.vision_tower.slot_mlp[0].weight[:, -4 * NUM_CLASSES * 8:] = 0.5
    model.model.vision_tower.clear_token_cache()
    moved = dict(VLMPolicy(model, processor, "test").score([request])[0])
    assert max(abs(before[a] - moved[a]) for a in before) > 1e-3
    with pytest.raises(ValueError, match="grows only by features it lacks"):
        grow_vision_tower(model, processor, pairs)  # it has them already
    # and on by the goal tops: the same scores again until the new weights move
    model.model.vision_tower.clear_token_cache()
    before = dict(VLMPolicy(model, processor, "test").score([request])[0])
    heights = TinyLlavaSpec(**{**slots.__dict__, "vision": "board-heights"})
    model, processor = grow_vision_tower(model, processor, heights)
    tower = model.model.vision_tower
    assert tower.config.height_channels > 0 and tower.config.pair_distances == [1, 3]
    after = dict(VLMPolicy(model, processor, "test").score([request])[0])
    assert max(abs(before[a] - after[a]) for a in before) < 1e-5
    pixels = torch.rand(1, 3, 112, 112, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():  # the tops reach the tokens once the slots' weights on them move
        unmoved = tower._tokens(pixels)
        tower.slot_mlp[0].weight[:, -vision.HEIGHT_FEATURES:] = 0.5
        assert (tower._tokens(pixels) - unmoved).abs().max() > 1e-2
    plain = build_tiny_model(SPEC, tok, seed=1)
    with pytest.raises(ValueError, match="image_size: 32 -> 112"):
        grow_vision_tower(plain, build_processor(tok, SPEC), pairs)


def test_an_eval_tower_computes_each_image_once_and_gives_the_same_tokens():

    torch.manual_seed(0)
    tower = ColorSlotVisionModel(ColorSlotVisionConfig(image_size=32, hidden_size=16)).eval()
    goal, a, b = torch.rand(3, 3, 32, 32).unbind(0)
    with torch.no_grad():
        plain = tower._tokens(torch.stack([goal, a, b]))
        computed = []
        original = tower._tokens
        tower._tokens = lambda pixels: computed.append(len(pixels)) or original(pixels)
        first = tower(torch.stack([goal, a])).last_hidden_state
        second = tower(torch.stack([goal, b, goal])).last_hidden_state
    assert computed == [2, 1]  # the goal frame once, however often it comes
    assert torch.allclose(first, plain[:2], atol=1e-5) and torch.allclose(second, plain[[0, 2, 0]], atol=1e-5)
    with torch.no_grad():
        tower(torch.rand(vision.TOKEN_CACHE_ENTRIES + 5, 3, 32, 32))
    assert len(tower._token_cache) == vision.TOKEN_CACHE_ENTRIES
    tower.train()  # training computes every image with gradients, and forgets the cache
    assert len(tower._token_cache) == 0
    out = tower(torch.stack([goal])).last_hidden_state
    assert out.requires_grad and computed[-1] == 1
