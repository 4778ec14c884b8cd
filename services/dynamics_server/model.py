"""The diffusion dynamics model (paper section 4.2): ``diffusers``
``StableDiffusionInstructPix2PixPipeline`` for both a real InstructPix2Pix checkpoint
in a local directory and the embedded default, a small pipeline of the same
architecture built from configs here and trained from scratch on this project's
transitions. One code path; only the configs differ.

(I_t, a_t) -> I_{t+1}: the current image is encoded by the VAE (its latent mode,
unscaled, as InstructPix2Pix does) and concatenated to the noisy latent (UNet
``in_channels`` 8); the action text, through the text encoder, is the
cross-attention condition; the denoised latent is decoded into the imagined image.

Images come in and go out at their own size (224x224 from the simulator); the model
works at its internal square resolution (``image_size`` in ``dynamics.json`` beside
the weights: 112 for the embedded default, 512 for a real InstructPix2Pix), resizing
on the way in and out.

Sampling is deterministic for a seed: every image of a batch has its own
``torch.Generator`` seeded with its own seed (the first latent, and the step noise
of an ancestral scheduler such as a real checkpoint's Euler a; the default's DDIM
with eta 0 adds none), so an image's result does not depend on what it was batched
with (up to float rounding of batched kernels).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import threading
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from services.common.actions import COLORS, DONE, VERBS
from services.common.devices import MODEL_LOADING, DeviceError, pick_device

CONFIG_FILE = "dynamics.json"  # our sampling defaults and internal size, beside model_index.json
MODEL_INDEX = "model_index.json"
TOKEN_SPECIALS = ("<pad>", "<unk>", "<s>", "</s>")


class ModelLoadError(RuntimeError):
    """A checkpoint directory that cannot be loaded (missing, incomplete, wrong kind)."""


@dataclass(frozen=True)
class TinyDynamicsSpec:
    """Sizes of the embedded default (a few MB in fp16). ``image_size`` is the
    internal resolution; the VAE downsamples by 2 ** (len(vae_channels) - 1)."""

    image_size: int = 112
    vae_channels: tuple[int, ...] = (16, 32, 64)  # 4x downsampling: 28x28 latents at 112
    vae_layers: int = 1
    latent_channels: int = 4
    unet_channels: tuple[int, ...] = (32, 64, 64)
    unet_layers: int = 1
    attention_head_dim: int = 8
    norm_groups: int = 8
    text_hidden: int = 64
    text_layers: int = 2
    text_heads: int = 2
    max_text_tokens: int = 8  # "<s> pick up red </s>" is 5

    @classmethod
    def from_dict(cls, values: dict) -> TinyDynamicsSpec:
        known = {k: (tuple(v) if isinstance(v, list) else v) for k, v in values.items()}
        unknown = sorted(set(known) - set(cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"unknown TinyDynamicsSpec field(s) {', '.join(unknown)}; "
                             f"known: {', '.join(cls.__dataclass_fields__)}")
        return cls(**known)

    def check(self) -> None:
        factor = 2 ** (len(self.vae_channels) - 1)
        unet_factor = 2 ** (len(self.unet_channels) - 1)
        if self.image_size % (factor * unet_factor):
            raise ValueError(f"image_size {self.image_size} must be a multiple of {factor * unet_factor} "
                             f"(VAE downsampling {factor} x UNet downsampling {unet_factor})")
        for name in ("vae_channels", "unet_channels"):
            for c in getattr(self, name):
                if c % self.norm_groups:
                    raise ValueError(f"{name} {getattr(self, name)} must be multiples of norm_groups "
                                     f"{self.norm_groups}")


@dataclass
class SamplingConfig:
    """How the model samples by default, and at what resolution it works. Written to
    ``dynamics.json`` in the checkpoint; a directory without one (a real
    InstructPix2Pix) gets the paper's settings at 512 px."""

    image_size: int = 512
    num_inference_steps: int = 50
    guidance_scale: float = 10.0  # text (action) guidance
    image_guidance_scale: float = 1.5
    extra: dict = field(default_factory=dict)  # what training wrote (spec, phases): informational

    @classmethod
    def read(cls, path: Path) -> SamplingConfig | None:
        file = path / CONFIG_FILE
        if not file.exists():
            return None
        data = json.loads(file.read_text())
        known = {k: data[k] for k in ("image_size", "num_inference_steps", "guidance_scale", "image_guidance_scale")
                 if k in data}
        return cls(**known, extra={k: v for k, v in data.items() if k not in known})

    def write(self, path: Path) -> None:
        data = {**self.extra, **{k: v for k, v in asdict(self).items() if k != "extra"}}
        (path / CONFIG_FILE).write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")


# --------------------------------------------------------------------------- building


def action_vocabulary() -> list[str]:
    """Every word an action can contain (verbs, colours, ``done``), sorted."""
    return sorted({w for verb in VERBS for w in verb.split()} | set(COLORS) | {DONE})


def build_tokenizer(max_length: int = 8):
    """A word-level tokenizer over the action vocabulary, usable as the pipeline's
    tokenizer: ``<s> words </s>``, padded with ``<pad>`` to ``model_max_length``."""
    from tokenizers import Tokenizer, models, pre_tokenizers, processors
    from transformers import PreTrainedTokenizerFast

    vocab = {token: i for i, token in enumerate(list(TOKEN_SPECIALS) + action_vocabulary())}
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    core.post_processor = processors.TemplateProcessing(
        single="<s> $A </s>", special_tokens=[("<s>", vocab["<s>"]), ("</s>", vocab["</s>"])]
    )
    return PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token="<pad>",
        unk_token="<unk>",
        bos_token="<s>",
        eos_token="</s>",
        model_max_length=max_length,
    )


def build_tiny_pipeline(spec: TinyDynamicsSpec | None = None, seed: int = 0):
    """An untrained InstructPix2Pix pipeline of the embedded default's sizes."""
    from diffusers import AutoencoderKL, DDIMScheduler, StableDiffusionInstructPix2PixPipeline, UNet2DConditionModel
    from transformers import CLIPTextConfig, CLIPTextModel

    spec = spec or TinyDynamicsSpec()
    spec.check()
    torch.manual_seed(seed)
    tokenizer = build_tokenizer(spec.max_text_tokens)
    vae_factor = 2 ** (len(spec.vae_channels) - 1)
    vae = AutoencoderKL(
        in_channels=3,
        out_channels=3,
        down_block_types=("DownEncoderBlock2D",) * len(spec.vae_channels),
        up_block_types=("UpDecoderBlock2D",) * len(spec.vae_channels),
        block_out_channels=tuple(spec.vae_channels),
        layers_per_block=spec.vae_layers,
        latent_channels=spec.latent_channels,
        norm_num_groups=spec.norm_groups,
        sample_size=spec.image_size,
        scaling_factor=1.0,  # set from the latents' spread after the VAE is trained
    )
    n = len(spec.unet_channels)
    unet = UNet2DConditionModel(
        sample_size=spec.image_size // vae_factor,
        in_channels=2 * spec.latent_channels,  # noisy latent + image latent
        out_channels=spec.latent_channels,
        layers_per_block=spec.unet_layers,
        block_out_channels=tuple(spec.unet_channels),
        down_block_types=("DownBlock2D",) + ("CrossAttnDownBlock2D",) * (n - 1),
        up_block_types=("CrossAttnUpBlock2D",) * (n - 1) + ("UpBlock2D",),
        cross_attention_dim=spec.text_hidden,
        attention_head_dim=spec.attention_head_dim,
        norm_num_groups=spec.norm_groups,
    )
    text_encoder = CLIPTextModel(CLIPTextConfig(
        vocab_size=len(tokenizer),
        hidden_size=spec.text_hidden,
        intermediate_size=2 * spec.text_hidden,
        num_hidden_layers=spec.text_layers,
        num_attention_heads=spec.text_heads,
        max_position_embeddings=spec.max_text_tokens,
        projection_dim=spec.text_hidden,
        pad_token_id=tokenizer.pad_token_id,
        bos_token_id=tokenizer.bos_token_id,
        eos_token_id=tokenizer.eos_token_id,
    ))
    scheduler = DDIMScheduler(
        num_train_timesteps=1000,
        beta_schedule="scaled_linear",
        beta_start=0.00085,
        beta_end=0.012,
        clip_sample=False,
        set_alpha_to_one=False,
        steps_offset=1,
        prediction_type="epsilon",
        timestep_spacing="trailing",  # few-step sampling starts from pure noise
    )
    return StableDiffusionInstructPix2PixPipeline(
        vae=vae, text_encoder=text_encoder, tokenizer=tokenizer, unet=unet, scheduler=scheduler,
        safety_checker=None, feature_extractor=None, requires_safety_checker=False,
    )


# --------------------------------------------------------------------------- images


def to_model_input(images: Sequence[np.ndarray], size: int) -> torch.Tensor:
    """``(B, 3, size, size)`` float in [0, 1] from ``(H, W, 3)`` uint8 arrays."""
    out = []
    for image in images:
        array = np.asarray(image, dtype=np.uint8)
        if array.ndim != 3 or array.shape[2] != 3:
            raise ValueError(f"expected an (H, W, 3) uint8 image, got shape {array.shape}")
        if array.shape[:2] != (size, size):
            array = np.asarray(Image.fromarray(array).resize((size, size), Image.Resampling.BICUBIC
                                                             if size > array.shape[0] else Image.Resampling.BOX))
        out.append(torch.from_numpy(array.copy()).permute(2, 0, 1))
    return torch.stack(out).float() / 255.0


def from_model_output(images: np.ndarray, shapes: Sequence[tuple[int, int]]) -> list[np.ndarray]:
    """uint8 ``(H, W, 3)`` arrays at the requested ``(H, W)`` from float [0, 1] ``(B, S, S, 3)``."""
    out = []
    for array, (height, width) in zip(images, shapes, strict=True):
        pixels = np.clip(np.rint(np.asarray(array) * 255.0), 0, 255).astype(np.uint8)
        if pixels.shape[:2] != (height, width):
            pixels = np.asarray(Image.fromarray(pixels).resize((width, height), Image.Resampling.BICUBIC))
        out.append(np.ascontiguousarray(pixels))
    return out


# --------------------------------------------------------------------------- the model


@contextlib.contextmanager
def _no_progress_bars():
    """diffusers' and transformers' loading/saving bars off for the duration."""
    from diffusers.utils import logging as diffusers_logging
    from transformers.utils import logging as transformers_logging

    diffusers_logging.disable_progress_bar()
    transformers_logging.disable_progress_bar()
    try:
        yield
    finally:
        diffusers_logging.enable_progress_bar()
        transformers_logging.enable_progress_bar()


class DynamicsModel:
    """A loaded pipeline: imagines the next image of each (image, action)."""

    def __init__(self, pipeline, sampling: SamplingConfig, version: str, path: str | None = None):
        self.pipeline = pipeline
        self.pipeline.set_progress_bar_config(disable=True)
        self.sampling = sampling
        self.model_version = version
        self.path = path
        self._lock = threading.Lock()  # one sampling run at a time per model

    @property
    def image_size(self) -> int:
        return self.sampling.image_size

    @property
    def device(self) -> torch.device:
        return self.pipeline.unet.device

    @classmethod
    def build(cls, spec: TinyDynamicsSpec | None = None, seed: int = 0, num_inference_steps: int = 20,
              guidance_scale: float = 3.0, image_guidance_scale: float = 1.5) -> DynamicsModel:
        """An untrained embedded default (tests, benchmarks, the start of training)."""
        spec = spec or TinyDynamicsSpec()
        sampling = SamplingConfig(spec.image_size, num_inference_steps, guidance_scale, image_guidance_scale,
                                  extra={"spec": asdict(spec)})
        return cls(build_tiny_pipeline(spec, seed), sampling, "untrained")

    @classmethod
    def load(cls, path: str | Path, dtype: torch.dtype = torch.float32, device: str | None = "cpu") -> DynamicsModel:
        """Load a local ``save_pretrained`` pipeline directory (never a hub)."""
        from diffusers import StableDiffusionInstructPix2PixPipeline

        path = Path(path)
        try:
            target = pick_device(device)
        except DeviceError as exc:
            raise ModelLoadError(str(exc)) from exc
        if not path.is_dir():
            raise ModelLoadError(f"model directory {path} does not exist (expected a diffusers save_pretrained "
                                 "InstructPix2Pix directory)")
        if not (path / MODEL_INDEX).exists():
            raise ModelLoadError(f"{path} has no {MODEL_INDEX}: expected a diffusers pipeline directory "
                                 "(vae/, unet/, text_encoder/, tokenizer/, scheduler/)")
        try:
            with MODEL_LOADING, _no_progress_bars():  # no loading bars in service logs
                pipeline = StableDiffusionInstructPix2PixPipeline.from_pretrained(
                    str(path), dtype=dtype, local_files_only=True, safety_checker=None,
                    requires_safety_checker=False,
                )
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
            raise ModelLoadError(f"cannot load an InstructPix2Pix pipeline from {path}: {exc}") from exc
        sampling = SamplingConfig.read(path)
        if sampling is None:
            sampling = SamplingConfig(image_size=int(getattr(pipeline.vae.config, "sample_size", 512) or 512))
        pipeline.to(target)
        return cls(pipeline, sampling, checkpoint_version(path), str(path))

    def save(self, path: str | Path, dtype: torch.dtype = torch.float16) -> None:
        """``save_pretrained`` (safetensors, fp16 by default) plus ``dynamics.json``.
        The weights in memory become exactly those saved (rounded to ``dtype``), so
        this model and a fresh load of ``path`` imagine the same images."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self._cast(dtype)
        try:
            with _no_progress_bars():
                self.pipeline.save_pretrained(str(path), safe_serialization=True)
        finally:
            self._cast(torch.float32)
        self.sampling.write(path)

    def _cast(self, dtype: torch.dtype) -> None:
        # nn.Module.to itself: diffusers' override warns about an empty list of fp32 modules
        for name in ("vae", "unet", "text_encoder"):
            torch.nn.Module.to(getattr(self.pipeline, name), dtype=dtype)

    # ------------------------------------------------------------------ sampling
    @torch.inference_mode()
    def imagine(
        self,
        images: Sequence[np.ndarray],
        actions: Sequence[str],
        num_inference_steps: int | None = None,
        seed: int | Sequence[int] = 0,
        guidance_scale: float | None = None,
        image_guidance_scale: float | None = None,
    ) -> list[np.ndarray]:
        """The imagined next image of each ``(images[i], actions[i])``, one batch.
        ``seed``: one for all (each image is seeded with it) or one per image.
        Images are ``(H, W, 3)`` uint8 of any size; each answer has its input's size."""
        images, actions = list(images), list(actions)
        if len(images) != len(actions):
            raise ValueError(f"got {len(images)} images and {len(actions)} actions: expected one action per image")
        if not images:
            return []
        seeds = [int(seed)] * len(images) if isinstance(seed, (int, np.integer)) else [int(s) for s in seed]
        if len(seeds) != len(images):
            raise ValueError(f"got {len(seeds)} seeds for {len(images)} images")
        steps = int(num_inference_steps or self.sampling.num_inference_steps)
        if steps < 1:
            raise ValueError(f"num_inference_steps must be at least 1, got {steps}")
        shapes = [tuple(np.asarray(im).shape[:2]) for im in images]
        pixels = to_model_input(images, self.image_size).to(self.device)
        generators = [torch.Generator(device="cpu").manual_seed(s) for s in seeds]
        size = self.image_size
        factor = self.pipeline.vae_scale_factor
        latent_shape = (self.pipeline.vae.config.latent_channels, size // factor, size // factor)
        dtype = self.pipeline.unet.dtype
        # the first latent drawn per image on the CPU: the same noise whatever the device and batch
        latents = torch.stack([torch.randn(latent_shape, generator=g, dtype=torch.float32) for g in generators])
        with self._lock:
            out = self.pipeline(
                prompt=actions,
                image=pixels,
                num_inference_steps=steps,
                guidance_scale=self.sampling.guidance_scale if guidance_scale is None else guidance_scale,
                image_guidance_scale=(self.sampling.image_guidance_scale if image_guidance_scale is None
                                      else image_guidance_scale),
                latents=latents.to(self.device, dtype),
                generator=generators,  # per-image noise of ancestral schedulers (a real checkpoint's Euler a)
                output_type="np",
            ).images
        return from_model_output(out, shapes)


def checkpoint_version(path: Path) -> str:
    """A stable id of a checkpoint: the directory name and a hash of its weights and configs."""
    digest = hashlib.sha256()
    files = sorted(p for p in path.rglob("*") if p.is_file() and p.suffix in (".safetensors", ".json", ".txt"))
    for file in files:
        if file.name == "training_record.json" or "resume" in file.relative_to(path).parts:
            continue
        digest.update(str(file.relative_to(path)).encode())
        digest.update(str(file.stat().st_size).encode())
        with open(file, "rb") as f:
            digest.update(f.read(1 << 20))
    return f"{path.name}@{digest.hexdigest()[:12]}"


__all__ = [
    "CONFIG_FILE",
    "DynamicsModel",
    "ModelLoadError",
    "SamplingConfig",
    "TinyDynamicsSpec",
    "action_vocabulary",
    "build_tiny_pipeline",
    "build_tokenizer",
    "checkpoint_version",
    "from_model_output",
    "to_model_input",
]
