"""What the dynamics_server routes call: wire requests -> checked images, actions and
sampling settings -> the model, and back. No HTTP here: bad input is an
:class:`ImagineInputError`, :class:`~services.common.actions.ActionError` or
:class:`~services.common.images.ImageError` (the HTTP layer answers 422), a
checkpoint that cannot load a :class:`ModelLoadError`.

* :func:`prepare_imagine` checks a ``/v1/imagine`` request against the limits.
* :func:`run_steps` is what one batch runs: imagine steps grouped by their sampling
  settings, each group one pipeline call.
* :class:`LocalDynamics` is the dynamics role in process (same checks, no HTTP).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.actions import DONE, ActionError, normalize_action
from services.common.images import ImageError, decode_image, encode_image
from services.common.schemas import MIN_IMAGE_SIDE, ImagePayload, ImagineRequest, ImagineResponse

from .model import DynamicsModel, ModelLoadError

WARM_UP_SIDE = 64


class ImagineInputError(ValueError):
    """A request the limits refuse (too many actions, too many steps); the message says what is allowed."""


@dataclass(frozen=True)
class ImagineLimits:
    max_side: int = 1024
    max_actions: int = 10
    max_inference_steps: int = 100
    default_inference_steps: int | None = None  # None: the model's own

    @classmethod
    def from_settings(cls, settings) -> ImagineLimits:
        return cls(settings.image_max_side, settings.max_actions, settings.max_inference_steps,
                   settings.default_inference_steps)


@dataclass(frozen=True)
class ImagineStep:
    """One image to imagine: what a batch item is."""

    image: np.ndarray
    action: str
    num_inference_steps: int
    seed: int
    guidance_scale: float | None = None
    image_guidance_scale: float | None = None

    @property
    def settings(self) -> tuple:
        return (self.num_inference_steps, self.guidance_scale, self.image_guidance_scale)


@dataclass(frozen=True)
class PreparedImagine:
    image: np.ndarray
    actions: list[str]  # canonical
    num_inference_steps: int
    seed: int
    guidance_scale: float | None
    image_guidance_scale: float | None
    chained: bool  # the request gave 'actions' (frames are returned)

    def step(self, image: np.ndarray, k: int) -> ImagineStep:
        return ImagineStep(image, self.actions[k], self.num_inference_steps, self.seed + k, self.guidance_scale,
                           self.image_guidance_scale)


# --------------------------------------------------------------------------- inputs


def decode_square(payload: ImagePayload, name: str, max_side: int) -> np.ndarray:
    """Decode a square image of side 16..max_side; errors name the field."""
    if payload.width != payload.height:
        raise ImageError(f"{name}: image is {payload.width}x{payload.height}, expected a square image "
                         f"(the simulator's frames are 224x224)")
    if not MIN_IMAGE_SIDE <= payload.width <= max_side:
        raise ImageError(f"{name}: image is {payload.width}x{payload.height}, expected a side of "
                         f"{MIN_IMAGE_SIDE} to {max_side} pixels")
    try:
        return decode_image(payload, max_pixels=max_side * max_side)
    except ImageError as exc:
        raise ImageError(f"{name}: {exc}") from exc


def check_actions(texts: Sequence[str], name: str) -> list[str]:
    """Canonical spellings; an invalid action is an :class:`ActionError` naming its position."""
    out = []
    for i, text in enumerate(texts):
        where = name if name == "action" else f"{name}[{i}]"
        try:
            out.append(normalize_action(text))
        except ActionError as exc:
            raise ActionError(f"{where}: {exc.message}", got=exc.got, valid=exc.valid) from exc
    return out


def prepare_imagine(req: ImagineRequest, limits: ImagineLimits, model_default_steps: int) -> PreparedImagine:
    texts = req.action_list()
    if len(texts) > limits.max_actions:
        raise ImagineInputError(f"actions: {len(texts)} actions given, at most {limits.max_actions} may be chained "
                                "in one request")
    steps = req.num_inference_steps or min(limits.default_inference_steps or model_default_steps,
                                           limits.max_inference_steps)
    if not 1 <= steps <= limits.max_inference_steps:
        raise ImagineInputError(f"num_inference_steps: got {steps}, expected 1 to {limits.max_inference_steps}")
    actions = check_actions(texts, "action" if req.action is not None else "actions")
    image = decode_square(req.image, "image", limits.max_side)
    return PreparedImagine(image, actions, int(steps), int(req.seed or 0), req.guidance_scale,
                           req.image_guidance_scale, req.actions is not None)


def imagine_response(prepared: PreparedImagine, frames: list[np.ndarray], model_version: str,
                     latency_s: float) -> ImagineResponse:
    payloads = [encode_image(f) for f in frames]
    return ImagineResponse(
        image=payloads[-1],
        frames=payloads if prepared.chained else None,
        actions=prepared.actions,
        seed=prepared.seed,
        num_inference_steps=prepared.num_inference_steps,
        latency_ms=round(latency_s * 1000.0, 3),
        model_version=model_version,
    )


# --------------------------------------------------------------------------- running


def run_steps(model: DynamicsModel, steps: Sequence[ImagineStep]) -> list[np.ndarray]:
    """Imagine every step; steps with the same sampling settings share one pipeline
    call (each image keeps its own seed). ``done`` changes nothing: its image comes back."""
    out: list[np.ndarray | None] = [None] * len(steps)
    groups: dict[tuple, list[int]] = {}
    for i, step in enumerate(steps):
        if step.action == DONE:
            out[i] = step.image
        else:
            groups.setdefault(step.settings, []).append(i)
    for (num_steps, guidance, image_guidance), members in groups.items():
        images = model.imagine([steps[i].image for i in members], [steps[i].action for i in members], num_steps,
                               [steps[i].seed for i in members], guidance, image_guidance)
        for i, image in zip(members, images, strict=True):
            out[i] = image
    return out  # type: ignore[return-value]


def warm_up_step(side: int = WARM_UP_SIDE) -> ImagineStep:
    return ImagineStep(np.zeros((side, side, 3), dtype=np.uint8), "pick up red", 1, 0)


def load_model(path: str | Path, device: str | None = "cpu", warm_up: bool = True) -> DynamicsModel:
    """Load a checkpoint directory and (by default) imagine once, so a checkpoint
    that loads but cannot sample is refused before it serves."""
    try:
        model = DynamicsModel.load(path, device=device)
    except ModelLoadError:
        raise
    except Exception as exc:  # a corrupt file raises whatever its reader raises
        raise ModelLoadError(f"cannot load a checkpoint from {path}: {type(exc).__name__}: {exc}") from exc
    if warm_up:
        try:
            run_steps(model, [warm_up_step()])
        except Exception as exc:
            raise ModelLoadError(
                f"checkpoint {path} loaded but failed to imagine: {type(exc).__name__}: {exc}") from exc
    return model


class LocalDynamics:
    """The dynamics role in process: the same checks and sampling as the route,
    without HTTP or batching (meets ``orchestrator.clients.DynamicsClient``)."""

    def __init__(self, model: DynamicsModel, limits: ImagineLimits | None = None) -> None:
        self.model = model
        self.limits = limits or ImagineLimits()

    @classmethod
    def load(cls, path: str | Path, limits: ImagineLimits | None = None, device: str | None = "cpu"
             ) -> LocalDynamics:
        return cls(load_model(path, device), limits)

    @classmethod
    def from_settings(cls, settings, checkpoint: str | Path | None = None) -> LocalDynamics:
        """In process as the server would serve: the settings' checkpoint (unless one is
        given), device, limits and default denoising steps."""
        return cls.load(checkpoint or settings.checkpoint_path(), ImagineLimits.from_settings(settings),
                        settings.device)

    def imagine(self, request: ImagineRequest) -> ImagineResponse:
        started = time.perf_counter()
        prepared = prepare_imagine(request, self.limits, self.model.sampling.num_inference_steps)
        image, frames = prepared.image, []
        for k in range(len(prepared.actions)):
            image = run_steps(self.model, [prepared.step(image, k)])[0]
            frames.append(image)
        return imagine_response(prepared, frames, self.model.model_version, time.perf_counter() - started)


__all__ = [
    "ImagineInputError",
    "ImagineLimits",
    "ImagineStep",
    "LocalDynamics",
    "PreparedImagine",
    "check_actions",
    "decode_square",
    "imagine_response",
    "load_model",
    "prepare_imagine",
    "run_steps",
    "warm_up_step",
]
