"""The dynamics model: an InstructPix2Pix pipeline built from tiny configs, its
word-level tokenizer as the pipeline's tokenizer, save/load round trips (fp16
safetensors) that imagine the same images for a seed, batching that does not
change an image's result, and the errors of a bad directory."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.common.actions import COLORS, legal_actions
from services.dynamics_server.model import (
    CONFIG_FILE,
    DynamicsModel,
    ModelLoadError,
    TinyDynamicsSpec,
    build_tokenizer,
)

from .conftest import TINY, scene, tiny_model


def test_tokenizer_works_as_the_pipelines_tokenizer() -> None:
    tok = build_tokenizer(8)
    assert tok.model_max_length == 8
    ids = tok(["pick up red", "done", ""], padding="max_length", max_length=tok.model_max_length, truncation=True,
              return_tensors="pt").input_ids
    assert ids.shape == (3, 8)
    assert ids[0, 0] == tok.bos_token_id and ids[0, 4] == tok.eos_token_id and ids[0, 5] == tok.pad_token_id
    assert ids[2, :2].tolist() == [tok.bos_token_id, tok.eos_token_id]  # the unconditional prompt
    for action in legal_actions(COLORS):  # every word of every action is in the vocabulary
        assert tok.unk_token_id not in tok(action).input_ids, action
    assert tok.unk_token_id in tok("pick up teal").input_ids


def test_build_save_load_round_trip_imagines_the_same_images(tmp_path) -> None:
    model = tiny_model(0)
    image = scene(10, 20)
    model.save(tmp_path / "ckpt")  # weights in memory become the saved fp16 values
    before = model.imagine([image], ["pick up red"], 2, seed=7)[0]
    loaded = DynamicsModel.load(tmp_path / "ckpt")
    after = loaded.imagine([image], ["pick up red"], 2, seed=7)[0]
    assert before.shape == image.shape and before.dtype == np.uint8
    assert np.array_equal(before, after)
    assert loaded.model_version.startswith("ckpt@") and loaded.image_size == TINY.image_size
    assert json.loads((tmp_path / "ckpt" / CONFIG_FILE).read_text())["num_inference_steps"] == 2
    # fp16 safetensors everywhere, no pickle
    weights = sorted(p.relative_to(tmp_path / "ckpt").as_posix() for p in (tmp_path / "ckpt").rglob("*.safetensors"))
    assert weights == ["text_encoder/model.safetensors", "unet/diffusion_pytorch_model.safetensors",
                       "vae/diffusion_pytorch_model.safetensors"]
    assert not list((tmp_path / "ckpt").rglob("*.bin"))
    from safetensors import safe_open

    with safe_open(str(tmp_path / "ckpt" / "unet" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        assert str(f.get_tensor(next(iter(f.keys()))).dtype) == "torch.float16"
    # a copy of the directory is the same version
    import shutil

    shutil.copytree(tmp_path / "ckpt", tmp_path / "copy" / "ckpt")
    assert DynamicsModel.load(tmp_path / "copy" / "ckpt").model_version == loaded.model_version


def test_seeds_batching_and_sizes() -> None:
    model = tiny_model(0)
    a, b = scene(5, 5), scene(20, 30, color=(30, 30, 220))
    alone = model.imagine([a], ["insert red"], 2, seed=3)[0]
    again = model.imagine([a], ["insert red"], 2, seed=3)[0]
    other_seed = model.imagine([a], ["insert red"], 2, seed=4)[0]
    batched = model.imagine([b, a, b], ["pick up blue", "insert red", "done"], 2, seed=[1, 3, 2])
    assert np.array_equal(alone, again)
    assert not np.array_equal(alone, other_seed)
    assert np.abs(batched[1].astype(int) - alone).max() <= 1  # batching does not change an image's result
    big = model.imagine([np.zeros((64, 64, 3), np.uint8)], ["done"], 1)[0]
    assert big.shape == (64, 64, 3)  # any input size comes back at its size
    with pytest.raises(ValueError, match="one action per image"):
        model.imagine([a, b], ["done"], 1)
    with pytest.raises(ValueError, match="seeds"):
        model.imagine([a, b], ["done", "done"], 1, seed=[1])


def test_spec_checks() -> None:
    with pytest.raises(ValueError, match="multiple of"):
        TinyDynamicsSpec(image_size=30).check()
    with pytest.raises(ValueError, match="unknown TinyDynamicsSpec field"):
        TinyDynamicsSpec.from_dict({"widht": 3})
    assert TinyDynamicsSpec.from_dict({"vae_channels": [8, 16]}).vae_channels == (8, 16)
    TinyDynamicsSpec().check()  # the default's sizes fit


def test_bad_directories_are_model_load_errors(tmp_path) -> None:
    with pytest.raises(ModelLoadError, match="does not exist"):
        DynamicsModel.load(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ModelLoadError, match="model_index.json"):
        DynamicsModel.load(tmp_path / "empty")
    (tmp_path / "broken").mkdir()
    (tmp_path / "broken" / "model_index.json").write_text('{"_class_name": "StableDiffusionInstructPix2PixPipeline"}')
    with pytest.raises(ModelLoadError):
        DynamicsModel.load(tmp_path / "broken")
