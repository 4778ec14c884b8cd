"""Wire models (JSON over HTTP), following DESIGN.md section 3.

Field names here are part of the public contract: add fields freely, rename none.
Requests use ``extra="forbid"`` so a misspelt field is a 422 rather than silently
ignored; responses ignore unknown fields so an older client keeps working against a
newer server.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# Bounds shared with the services' settings and the image codec.
MIN_IMAGE_SIDE = 16
MAX_IMAGE_SIDE = 1024
MIN_PIECES = 2
MAX_PIECES = 8
MAX_PLAN_ACTIONS = 50
# A state token is a few kB for these scenes; the bound only stops abuse.
MAX_STATE_CHARS = 8 * 1024 * 1024
MAX_ACTION_CHARS = 200


class RequestModel(BaseModel):
    """Base of every request body: unknown fields are rejected."""

    model_config = ConfigDict(extra="forbid")


class ResponseModel(BaseModel):
    """Base of every response body: unknown fields are ignored when parsing."""

    model_config = ConfigDict(extra="ignore")


# --- images -----------------------------------------------------------------


class ImagePayload(BaseModel):
    """An image on the wire: a base64 PNG plus its declared size."""

    model_config = ConfigDict(extra="forbid")

    format: Literal["png"] = "png"
    data: str = Field(description="base64 (standard alphabet, padded) of the PNG bytes")
    width: int = Field(ge=1, description="image width in pixels")
    height: int = Field(ge=1, description="image height in pixels")


ImageSide = Annotated[int, Field(ge=MIN_IMAGE_SIDE, le=MAX_IMAGE_SIDE)]
# A square side, or [width, height].
ImageSize = ImageSide | tuple[ImageSide, ImageSide]


def image_size_wh(
    image_size: int | tuple[int, int] | list[int] | None, default: int | tuple[int, int]
) -> tuple[int, int]:
    """Resolve an ``image_size`` field (``None``, a square side, or ``[w, h]``) to ``(width, height)``."""
    size = default if image_size is None else image_size
    if isinstance(size, int):
        return (size, size)
    width, height = size
    return (int(width), int(height))


# --- tasks ------------------------------------------------------------------


class TaskSpec(BaseModel):
    """Everything that defines a board: the same spec always builds the same board.

    Frozen (and so hashable): services key their caches of compiled models on it.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    seed: int = Field(ge=0, description="generator seed")
    min_pieces: int = Field(MIN_PIECES, ge=MIN_PIECES, le=MAX_PIECES)
    max_pieces: int = Field(MAX_PIECES, ge=MIN_PIECES, le=MAX_PIECES)
    failure_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability that a primitive fails at random")
    generator_version: int = Field(1, ge=1, description="version of the task generator that builds the board")

    @model_validator(mode="after")
    def _pieces_ordered(self) -> TaskSpec:
        if self.max_pieces < self.min_pieces:
            raise ValueError(f"max_pieces ({self.max_pieces}) must be >= min_pieces ({self.min_pieces})")
        return self


class PieceInfo(BaseModel):
    """One piece of a board. Open: services may add fields."""

    model_config = ConfigDict(extra="allow")

    color: str
    kind: str = Field(description="the piece's shape family, e.g. 'brick' or 'peg'")
    status: str | None = Field(None, description="expert status: DONE, READY, BAD_B, BAD_D, BLOCKED_P, BLOCKED_S")
    index: int | None = None
    num_voxels: int | None = None


StateToken = Annotated[
    str, Field(min_length=1, max_length=MAX_STATE_CHARS, description="opaque, versioned state token")
]
ActionText = Annotated[str, Field(max_length=MAX_ACTION_CHARS, description="action text, e.g. 'pick up red'")]


# --- sim_worker -------------------------------------------------------------


class ResetRequest(RequestModel):
    task: TaskSpec
    init_seed: int = Field(ge=0, description="seed of the initial piece placement")
    image_size: ImageSize | None = None


class ResetResponse(ResponseModel):
    state: str
    goal_image: ImagePayload
    image: ImagePayload
    colors: list[str]
    pieces: list[PieceInfo]
    info: dict[str, Any] = Field(default_factory=dict)


class StepRequest(RequestModel):
    task: TaskSpec
    state: StateToken
    action: ActionText
    image_size: ImageSize | None = None


class StepResponse(ResponseModel):
    state: str
    image: ImagePayload
    executed: bool
    reason: str | None = None
    success: bool
    info: dict[str, Any] = Field(default_factory=dict)


class RolloutRequest(RequestModel):
    task: TaskSpec
    state: StateToken
    actions: list[ActionText] = Field(min_length=1, max_length=MAX_PLAN_ACTIONS)
    image_size: ImageSize | None = None
    return_frames: bool = False


class RolloutResponse(ResponseModel):
    state: str
    image: ImagePayload
    frames: list[ImagePayload] | None = None
    executed: list[bool]
    reasons: list[str | None]
    success: bool
    info: dict[str, Any] = Field(default_factory=dict)


class ExpertRequest(RequestModel):
    task: TaskSpec
    state: StateToken


class ExpertResponse(ResponseModel):
    action: str
    acceptable: list[str] = Field(default_factory=list, description="every action the expert would accept now")
    piece_status: dict[str, str]
    task_status: str


class DescribeRequest(RequestModel):
    task: TaskSpec


class DescribeResponse(ResponseModel):
    seed: int
    colors: list[str]
    board_color: str
    pieces: list[PieceInfo]
    edges: list[tuple[str, str]] = Field(description="dependency edges (a, b): piece a must go in before piece b")
    board_size: list[int]
    depth: int
    generator_version: int


# --- common -----------------------------------------------------------------


class FieldError(ResponseModel):
    field: str
    message: str
    got: Any = None


class ErrorResponse(ResponseModel):
    error: str
    detail: Any = None
    request_id: str | None = None


class HealthResponse(ResponseModel):
    status: str


class ReadyResponse(ResponseModel):
    status: str
    reason: str | None = None


__all__ = [
    "MAX_ACTION_CHARS",
    "MAX_IMAGE_SIDE",
    "MAX_PIECES",
    "MAX_PLAN_ACTIONS",
    "MAX_STATE_CHARS",
    "MIN_IMAGE_SIDE",
    "MIN_PIECES",
    "ActionText",
    "DescribeRequest",
    "DescribeResponse",
    "ErrorResponse",
    "ExpertRequest",
    "ExpertResponse",
    "FieldError",
    "HealthResponse",
    "ImagePayload",
    "ImageSide",
    "ImageSize",
    "PieceInfo",
    "ReadyResponse",
    "RequestModel",
    "ResetRequest",
    "ResetResponse",
    "ResponseModel",
    "RolloutRequest",
    "RolloutResponse",
    "StateToken",
    "StepRequest",
    "StepResponse",
    "TaskSpec",
    "image_size_wh",
]
