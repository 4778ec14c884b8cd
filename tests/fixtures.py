"""The tiny real models the tests build (a few hundred kB each, seconds on a CPU): one
place for their sizes, so every test that needs "a VLM checkpoint" or "a dynamics
pipeline" gets the same one."""

from __future__ import annotations

from pathlib import Path

from services.dynamics_server.model import DynamicsModel, TinyDynamicsSpec
from services.vlm_server.model import TinyLlavaSpec, VLMPolicy, build_processor, build_tiny_model, build_tokenizer

TINY_VLM = TinyLlavaSpec(image_size=32, vision_hidden=32, vision_layers=1, text_hidden=32, text_layers=1)
# a board-concepts tower at 112 px: the readers' tests (upright, placed tops, relations)
TINY_CONCEPTS = TinyLlavaSpec(vision="board-concepts", image_size=112, vision_hidden=32, vision_layers=1,
                              text_hidden=32, text_layers=1, text_heads=2)
TINY_DYNAMICS = TinyDynamicsSpec(image_size=32, vae_channels=(8, 16), unet_channels=(16, 32), norm_groups=8,
                                 text_hidden=32, attention_head_dim=8, text_layers=1)


def save_tiny_vlm(path: Path, version: str = "tiny", seed: int = 0, spec: TinyLlavaSpec = TINY_VLM) -> Path:
    """An untrained tiny VLM checkpoint of ``spec`` at ``path`` (``save_pretrained`` format)."""
    tok = build_tokenizer()
    VLMPolicy(build_tiny_model(spec, tok, seed=seed), build_processor(tok, spec), version).save(path)
    return path


def tiny_dynamics(seed: int = 0, steps: int = 2) -> DynamicsModel:
    """An untrained tiny InstructPix2Pix pipeline (32 px inside) with ``steps`` denoising steps."""
    return DynamicsModel.build(TINY_DYNAMICS, seed=seed, num_inference_steps=steps, guidance_scale=2.0,
                               image_guidance_scale=1.5)
