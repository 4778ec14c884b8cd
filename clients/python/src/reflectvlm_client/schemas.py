"""The wire models of the ReflectVLM services (JSON over HTTP; DESIGN.md section 3).

Their one home: the services import them from here (``services/common/schemas.py``
re-exports this module), so a client built on this package and the servers read the
same contract. Field names are part of the public contract: add fields freely, rename
none. Requests use ``extra="forbid"`` so a misspelt field is a 422 rather than
silently ignored; responses ignore unknown fields so an older client keeps working
against a newer server.

Two checks need tables that only the services hold: the colour palette of the action
grammar and the task generator's supported versions. Standing alone this package
checks the shape (distinct colour names, a version >= 1) and leaves the rest to the
server; a process of the project installs the tables with :func:`install_server_rules`
(``services.common.schemas`` does it on import), and then every model checks as the
servers do.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

MAX_SEED = 2**63 - 1
"""The largest board and placement seed: a signed 64-bit integer, what the simulator's state token carries."""

GENERATOR_VERSION = 1
"""The task generator version a :class:`TaskSpec` asks for unless told otherwise (the
simulator's current one; an older supported one still builds the same boards)."""


class _ServerRules:
    """The tables of :func:`install_server_rules` (``None``: not installed, the server checks)."""

    colors: tuple[str, ...] | None = None
    generator_versions: tuple[int, ...] | None = None


_RULES = _ServerRules()


def install_server_rules(*, colors: Sequence[str], generator_versions: Sequence[int]) -> None:
    """Check colours against ``colors`` (the palette) and ``TaskSpec.generator_version``
    against ``generator_versions`` from now on, in every model of this process, with the
    servers' messages (and list the versions in the JSON schema). The services call it
    on import; a plain client has no need to."""
    _RULES.colors = tuple(colors)
    _RULES.generator_versions = tuple(int(v) for v in generator_versions)


def _generator_version_schema(schema: dict[str, Any]) -> None:
    if _RULES.generator_versions is not None:
        schema["enum"] = list(_RULES.generator_versions)
    else:
        schema["minimum"] = 1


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
    """Base of every request body: unknown fields are rejected, and so are NaN and
    Infinity (not JSON, though Python's parser accepts them)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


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

    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)

    seed: int = Field(ge=0, le=MAX_SEED, description="generator seed (a signed 64-bit integer, >= 0)")
    min_pieces: int = Field(MIN_PIECES, ge=MIN_PIECES, le=MAX_PIECES)
    max_pieces: int = Field(MAX_PIECES, ge=MIN_PIECES, le=MAX_PIECES)
    failure_rate: float = Field(0.0, ge=0.0, le=1.0, description="probability that a primitive fails at random")
    generator_version: int = Field(
        GENERATOR_VERSION,
        description="version of the task generator that builds the board",
        json_schema_extra=_generator_version_schema,
    )

    @field_validator("generator_version")
    @classmethod
    def _supported_version(cls, value: int) -> int:
        supported_versions = _RULES.generator_versions
        if supported_versions is None:
            if value < 1:
                raise ValueError(f"generator_version {value} is not supported: versions start at 1")
        elif value not in supported_versions:
            supported = ", ".join(str(v) for v in supported_versions)
            raise ValueError(f"generator_version {value} is not supported by this simulator; supported: {supported}")
        return value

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
    init_seed: int = Field(ge=0, le=MAX_SEED, description="seed of the initial piece placement (a signed 64-bit "
                           "integer, >= 0: the state token carries it)")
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


class PieceFactsModel(ResponseModel):
    """What the simulator knows of one piece: the ground truth that perception is checked against."""

    at_goal: bool = Field(description="at its goal pose in the board")
    upright: bool = Field(description="standing as it stands in the goal (not lying on its side)")
    held: bool = Field(description="in the gripper")
    misplaced: bool = Field(description="in the board area but off its goal (only after failures)")


class ExpertResponse(ResponseModel):
    action: str
    acceptable: list[str] = Field(default_factory=list, description="every action the expert would accept now")
    piece_status: dict[str, str]
    task_status: str
    steps_to_goal: int | None = Field(
        None,
        description="steps the expert takes from here to the goal if every primitive succeeds (abstract rollout of "
        "Algorithm 3 over the piece facts; null beyond 50)",
    )
    piece_facts: dict[str, PieceFactsModel] = Field(
        default_factory=dict, description="per colour, the privileged facts the statuses are computed from")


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


class ValidationErrorResponse(ResponseModel):
    """A malformed request (422): each field that is wrong, why, and what came."""

    error: Literal["invalid request"]
    detail: list[FieldError] = Field(description="one entry per wrong field; ``got`` is null for a missing one")


class HealthResponse(ResponseModel):
    """``GET /healthz``: the process is alive."""

    status: str


class ReadinessResponse(ResponseModel):
    """``GET /readyz``: ``ready`` (200) or ``not ready`` (503) with the reason."""

    status: Literal["ready", "not ready"]
    reason: str | None = Field(None, description="why not ready (absent when ready)")
    final: bool = Field(False, description="the service will not become ready by itself (only when not ready)")


ReadyResponse = ReadinessResponse


__all__ = [
    "GENERATOR_VERSION",
    "MAX_ACTION_CHARS",
    "MAX_IMAGE_SIDE",
    "MAX_PIECES",
    "MAX_PLAN_ACTIONS",
    "MAX_SEED",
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
    "PieceFactsModel",
    "PieceInfo",
    "ReadinessResponse",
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
    "ValidationErrorResponse",
    "image_size_wh",
    "install_server_rules",
]


# --- vlm_server -------------------------------------------------------------

MAX_HISTORY_ACTIONS = 50  # the prompt shows the last 10; more is accepted and cut
MAX_REFLECT_PLAN = 10
MAX_TOP_K = 64
MAX_CHAT_TOKENS = 512
MAX_CHAT_MESSAGES = 64
MAX_GUIDED_CHOICES = 64  # every choice is scored in one pass (a board has at most 33 legal actions)
MAX_GUIDED_CHOICE_CHARS = MAX_ACTION_CHARS
MAX_GUIDED_TOTAL_CHARS = 2048  # all choices together: their tokens are one sequence in that pass
UNSUPPORTED_GUIDES = ("guided_json", "guided_regex", "guided_grammar")  # vLLM's other guided-decoding fields


def check_colors(value: Any) -> list[str]:
    """The board's colours: 1..MAX_PIECES distinct names from the palette (case and
    surrounding spaces ignored), in the order given. The palette is checked once
    :func:`install_server_rules` gave it (the services do), else by the server."""
    palette = _RULES.colors
    valid = ", ".join(palette) if palette is not None else ""
    chosen = f", chosen from: {valid}" if palette is not None else ""
    if not isinstance(value, list) or not value:
        raise ValueError(f"colors must be a non-empty list of the board's piece colours{chosen}")
    if not all(isinstance(c, str) for c in value):
        raise ValueError(f"colors must be colour names (strings){chosen}")
    colors = [c.strip().lower() for c in value]
    unknown = [c for c in colors if palette is not None and c not in palette]
    if unknown:
        raise ValueError(f"unknown colour(s) {', '.join(repr(c) for c in unknown)}: valid colours are {valid}")
    dupes = sorted({c for c in colors if colors.count(c) > 1})
    if dupes:
        raise ValueError(f"duplicate colour(s) {', '.join(repr(c) for c in dupes)}: each colour may appear once")
    if len(colors) > MAX_PIECES:
        raise ValueError(f"at most {MAX_PIECES} colours (one per piece), got {len(colors)}")
    return colors


BoardColors = Annotated[
    list[str],
    Field(
        description="the colours of the pieces on this board (1..8 distinct palette names)",
        json_schema_extra={"minItems": 1, "maxItems": MAX_PIECES},
    ),
]


class _PolicyRequest(RequestModel):
    goal_image: ImagePayload = Field(description="the goal state (the board fully assembled)")
    image: ImagePayload = Field(description="the current observation")
    history: list[ActionText] = Field(
        default_factory=list,
        max_length=MAX_HISTORY_ACTIONS,
        description="actions executed so far, oldest first (the prompt shows the last 10)",
    )
    colors: BoardColors
    top_k: int | None = Field(
        None, ge=1, le=MAX_TOP_K, description="return only the k best candidates (default: every legal action)"
    )

    @field_validator("colors", mode="before")
    @classmethod
    def _check_colors(cls, value: Any) -> list[str]:
        return check_colors(value)


class ProposeRequest(_PolicyRequest):
    """``POST /v1/propose``: the next action from the goal and current images."""


class ReflectRequest(_PolicyRequest):
    """``POST /v1/reflect``: the next action, revised after seeing where the plan leads."""

    future_image: ImagePayload = Field(description="the (imagined) state after executing the whole plan")
    plan: list[ActionText] = Field(
        min_length=1, max_length=MAX_REFLECT_PLAN, description="the planned next actions (1..10)"
    )


class ActionCandidate(ResponseModel):
    action: str
    logprob: float = Field(description="log-probability of the action text under the model (EOS included)")


class PolicyResponse(ResponseModel):
    """Answer of ``/v1/propose`` and ``/v1/reflect``."""

    action: str = Field(description="the best legal action")
    candidates: list[ActionCandidate] = Field(description="legal actions, best first (top_k of them if asked)")
    model_version: str
    latency_ms: float = Field(description="time spent in the server, queueing and batching included")


ProposeResponse = PolicyResponse
ReflectResponse = PolicyResponse


class PerceiveRequest(RequestModel):
    """``POST /v1/perceive``: what the policy's vision tower reads in one frame."""

    image: ImagePayload = Field(description="the frame to read")
    colors: BoardColors

    @field_validator("colors", mode="before")
    @classmethod
    def _check_colors(cls, value: Any) -> list[str]:
        return check_colors(value)


class PieceReading(ResponseModel):
    """What the tower reads of one colour, each a chance in [0, 1] (the simulator's
    PieceFactsModel is the truth it is trained against)."""

    present: float = Field(description="the piece shows in the frame")
    at_goal: float = Field(description="at its goal pose in the board")
    held: float = Field(description="in the gripper")
    upright: float = Field(description="standing as it stands in the goal")
    misplaced: float = Field(description="in the board area but off its goal")


class PerceiveResponse(ResponseModel):
    """Answer of ``/v1/perceive``: the reading of every colour asked for."""

    readings: dict[str, PieceReading]
    model_version: str
    latency_ms: float = Field(description="time spent in the server, queueing and batching included")


# OpenAI-compatible chat subset. Requests ignore fields they do not know (OpenAI
# clients send many optional parameters); the ones this server cannot honour are
# checked explicitly.


class ChatTextPart(BaseModel):
    model_config = ConfigDict(extra="ignore")

    type: Literal["text"]
    text: str


class ChatImageURL(BaseModel):
    model_config = ConfigDict(extra="ignore")

    url: str = Field(description="a 'data:image/png;base64,...' URL (nothing is fetched from the network)")
    detail: str | None = None


class ChatImagePart(BaseModel):
    model_config = ConfigDict(extra="ignore")

    type: Literal["image_url"]
    image_url: ChatImageURL


ChatContentPart = Annotated[ChatTextPart | ChatImagePart, Field(discriminator="type")]


class ChatMessage(BaseModel):
    model_config = ConfigDict(extra="ignore")

    role: Literal["system", "developer", "user", "assistant", "tool"]
    content: str | list[ChatContentPart] | None = None


class ChatStreamOptions(BaseModel):
    model_config = ConfigDict(extra="ignore")

    include_usage: bool = Field(False, description="send a last chunk with the usage (and choices: [])")


GUIDED_CHOICE_SCHEMA = {"type": "array", "items": {"type": "string", "minLength": 1, "pattern": r"\S",
                                                   "maxLength": MAX_GUIDED_CHOICE_CHARS},
                        "minItems": 1, "maxItems": MAX_GUIDED_CHOICES, "uniqueItems": True}


class ChatCompletionRequest(BaseModel):
    """``POST /v1/chat/completions``: greedy decoding; ``temperature`` is accepted and ignored.
    With ``guided_choice`` (or ``structured_outputs.choice``) the answer is exactly one
    of the choices: each is scored under the model as the legal actions are, the best
    one answered. ``stream=true`` answers server-sent events of chat.completion.chunk."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)

    model: str = Field(description="any name; the answer names the model actually served")
    messages: list[ChatMessage] = Field(min_length=1, max_length=MAX_CHAT_MESSAGES)
    max_tokens: int | None = Field(
        None, ge=1, le=MAX_CHAT_TOKENS, description="new tokens at most (default 16; a guided choice is never cut)")
    max_completion_tokens: int | None = Field(None, ge=1, le=MAX_CHAT_TOKENS, description="alias of max_tokens")
    temperature: float | None = Field(None, ge=0, le=2, description="accepted and ignored (decoding is greedy)")
    n: int = Field(1, description="only 1 is supported")
    stream: bool = Field(False, description="answer server-sent events (chat.completion.chunk, then [DONE])")
    stream_options: ChatStreamOptions | None = Field(None, description="with stream: include_usage")
    # checked by the server (services.vlm_server.service.chat_choices), so that a bad list is
    # a 422 whose "error" says what was expected and what came, as OpenAI clients show it
    guided_choice: Any = Field(
        None, description=f"vLLM's extra field: the answer is exactly one of these (1 to {MAX_GUIDED_CHOICES} "
        f"distinct strings, each at most {MAX_GUIDED_CHOICE_CHARS} characters, {MAX_GUIDED_TOTAL_CHARS} in all), "
        "chosen by the model's scores",
        json_schema_extra=GUIDED_CHOICE_SCHEMA)
    structured_outputs: dict[str, Any] | None = Field(
        None, description="vLLM's newer form: {\"choice\": [...]} is guided_choice; nothing else is supported")

    @model_validator(mode="before")
    @classmethod
    def _no_other_guides(cls, value: Any) -> Any:
        if isinstance(value, dict):
            given = [k for k in UNSUPPORTED_GUIDES if value.get(k) is not None]
            if given:
                raise ValueError(f"{', '.join(given)} is not supported: the only constrained decoding here is "
                                 "guided_choice (a list of strings)")
        return value

    @field_validator("n")
    @classmethod
    def _one_choice(cls, value: int) -> int:
        if value != 1:
            raise ValueError(f"only n=1 is supported, got n={value}")
        return value


class ChatResponseMessage(ResponseModel):
    role: Literal["assistant"] = "assistant"
    content: str


class ChatChoice(ResponseModel):
    index: int = 0
    message: ChatResponseMessage
    finish_reason: str = "stop"


class ChatUsage(ResponseModel):
    prompt_tokens: int
    completion_tokens: int
    total_tokens: int


class ChatCompletionResponse(ResponseModel):
    id: str
    object: Literal["chat.completion"] = "chat.completion"
    created: int
    model: str
    choices: list[ChatChoice]
    usage: ChatUsage


class ChatDelta(ResponseModel):
    role: Literal["assistant"] | None = None
    content: str | None = None


class ChatChunkChoice(ResponseModel):
    index: int = 0
    delta: ChatDelta
    finish_reason: str | None = None


class ChatCompletionChunk(ResponseModel):
    """One server-sent event of a streamed chat (``data: {...}``; the stream ends with
    ``data: [DONE]``): the role first, then the content in pieces, then ``finish_reason``,
    then (``stream_options.include_usage``) the usage with ``choices: []``."""

    id: str
    object: Literal["chat.completion.chunk"] = "chat.completion.chunk"
    created: int
    model: str
    choices: list[ChatChunkChoice]
    usage: ChatUsage | None = None


class ModelCard(ResponseModel):
    id: str
    object: Literal["model"] = "model"
    owned_by: str = "reflectvlm"


class ModelList(ResponseModel):
    object: Literal["list"] = "list"
    data: list[ModelCard]


class ReloadRequest(RequestModel):
    checkpoint: str = Field(
        min_length=1, max_length=4096,
        description="a local checkpoint directory under the server's reload roots (REFLECTVLM_VLM_RELOAD_ROOTS, "
        "REFLECTVLM_DYN_RELOAD_ROOTS); relative: under those roots",
    )


class ReloadResponse(ResponseModel):
    model_version: str
    previous_version: str | None = None
    checkpoint: str


__all__ += [
    "GUIDED_CHOICE_SCHEMA",
    "MAX_CHAT_MESSAGES",
    "MAX_CHAT_TOKENS",
    "MAX_GUIDED_CHOICES",
    "MAX_GUIDED_CHOICE_CHARS",
    "MAX_GUIDED_TOTAL_CHARS",
    "MAX_HISTORY_ACTIONS",
    "MAX_REFLECT_PLAN",
    "MAX_TOP_K",
    "ActionCandidate",
    "BoardColors",
    "ChatChoice",
    "ChatChunkChoice",
    "ChatCompletionChunk",
    "ChatCompletionRequest",
    "ChatCompletionResponse",
    "ChatContentPart",
    "ChatDelta",
    "ChatImagePart",
    "ChatImageURL",
    "ChatMessage",
    "ChatResponseMessage",
    "ChatStreamOptions",
    "ChatTextPart",
    "ChatUsage",
    "ModelCard",
    "ModelList",
    "PerceiveRequest",
    "PerceiveResponse",
    "PieceReading",
    "PolicyResponse",
    "ProposeRequest",
    "ProposeResponse",
    "ReflectRequest",
    "ReflectResponse",
    "ReloadRequest",
    "ReloadResponse",
    "UNSUPPORTED_GUIDES",
    "check_colors",
]


# --- dynamics_server --------------------------------------------------------

MAX_INFERENCE_STEPS = 1000  # the schema's bound; the server's own limit is a setting (100 by default)
MAX_IMAGINE_ACTIONS = MAX_PLAN_ACTIONS  # the schema's bound; the server's own limit is a setting (10)
MAX_GUIDANCE_SCALE = 100.0


class ImagineRequest(RequestModel):
    """``POST /v1/imagine``: one step of the diffusion dynamics model, I_t, a_t ->
    I_{t+1}; with ``actions``, the steps chain (each imagined image is the input of
    the next)."""

    image: ImagePayload = Field(description="the current observation I_t (square)")
    action: ActionText | None = Field(None, description="one action, e.g. 'pick up red' (or give actions)")
    actions: list[ActionText] | None = Field(
        None, min_length=1, max_length=MAX_IMAGINE_ACTIONS,
        description="actions to imagine one after the other (or give action)",
    )
    num_inference_steps: int | None = Field(
        None, ge=1, le=MAX_INFERENCE_STEPS, description="denoising steps per imagined image (default: the model's)"
    )
    seed: int | None = Field(
        None, ge=0, le=2**63 - 1, description="seed of the sampling noise (default 0); step k of a chain uses seed + k"
    )
    guidance_scale: float | None = Field(
        None, ge=0, le=MAX_GUIDANCE_SCALE, description="action (text) guidance (default: the model's)"
    )
    image_guidance_scale: float | None = Field(
        None, ge=0, le=MAX_GUIDANCE_SCALE, description="image guidance (default: the model's)"
    )

    @model_validator(mode="after")
    def _one_of_action_or_actions(self) -> ImagineRequest:
        if (self.action is None) == (self.actions is None):
            raise ValueError("give exactly one of 'action' (one step) or 'actions' (a chain of steps)")
        return self

    def action_list(self) -> list[str]:
        return [self.action] if self.action is not None else list(self.actions or [])


class ImagineResponse(ResponseModel):
    """Answer of ``/v1/imagine``."""

    image: ImagePayload = Field(description="the imagined image after the (last) action, the input's size")
    frames: list[ImagePayload] | None = Field(
        None, description="with 'actions': every imagined image in order (the last is 'image')"
    )
    actions: list[str] = Field(description="the actions imagined, canonical spelling")
    seed: int
    num_inference_steps: int
    latency_ms: float = Field(description="time spent in the server, queueing and batching included")
    model_version: str


__all__ += [
    "MAX_GUIDANCE_SCALE",
    "MAX_IMAGINE_ACTIONS",
    "MAX_INFERENCE_STEPS",
    "ImagineRequest",
    "ImagineResponse",
]


# --- orchestrator -----------------------------------------------------------

DEFAULT_HORIZON = 5  # the paper's H
MAX_HORIZON = 50
MAX_REFLECT_ROUNDS = 5  # what the API accepts: each round costs up to H proposals and H imagined steps
MAX_STEPS = 50  # the paper's step limit of an episode
MAX_MCTS_ITERATIONS = 10_000
AVOID_REFUSED_HELP = ("VLM modes: take the policy's best action that the simulator has not refused at this state "
                      "since the last executed one (by default the paper's protocol: a refused action, which changes "
                      "nothing, may be asked for again)")


class EpisodeRequest(RequestModel):
    """``POST /v1/episodes``: run one episode of a planner mode on a board."""

    task: TaskSpec
    init_seed: int = Field(0, ge=0, description="seed of the initial table layout")
    mode: str = Field(description="planner mode (a registered name: expert, random, propose, reflect-sim, mcts, ...)")
    horizon: int = Field(DEFAULT_HORIZON, ge=1, le=MAX_HORIZON, description="reflection horizon H (reflect-* modes)")
    reflect_rounds: int = Field(1, ge=1, le=MAX_REFLECT_ROUNDS,
                                description="reflect-* modes: reflect again on a revised plan, up to this many rounds")
    avoid_refused: bool = Field(False, description=AVOID_REFUSED_HELP)
    max_steps: int = Field(MAX_STEPS, ge=1, description="step limit of the episode")
    mcts_iterations: int | None = Field(None, ge=1, le=MAX_MCTS_ITERATIONS,
                                        description="search iterations per step (mcts)")
    seed: int = Field(0, ge=0, description="planner seed (random)")


class EpisodeCreated(ResponseModel):
    episode_id: str
    status: str


class EvaluationRequest(RequestModel):
    """``POST /v1/evaluations``: a batch evaluation of planner modes on a task set."""

    modes: list[str] = Field(min_length=1, description="planner modes to compare")
    tasks: str = Field("eval100", description="task set: eval100, eval<N>, train, seeds:<a>-<b>, hard:<a>-<b>")
    limit: int = Field(0, ge=0, description="only the first N tasks of the set (0: all)")
    seeds: int = Field(1, ge=1, description="seed runs (init_seed 0..N-1)")
    max_steps: int = Field(MAX_STEPS, ge=1)
    concurrency: int = Field(2, ge=1, le=64, description="episodes in parallel")
    horizon: int = Field(DEFAULT_HORIZON, ge=1, le=MAX_HORIZON)
    reflect_rounds: int = Field(1, ge=1, le=MAX_REFLECT_ROUNDS)
    avoid_refused: bool = Field(False, description=AVOID_REFUSED_HELP)
    mcts_iterations: int | None = Field(None, ge=1, le=MAX_MCTS_ITERATIONS)
    filmstrips: int = Field(0, ge=0, description="draw filmstrips for the first N tasks (in the run directory)")
    video: bool = Field(False, description="also write an mp4 beside each filmstrip (needs filmstrips >= 1)")

    @model_validator(mode="after")
    def _video_needs_frames(self) -> EvaluationRequest:
        if self.video and self.filmstrips < 1:
            raise ValueError(f"video needs the frames of filmstrips >= 1 tasks, got filmstrips={self.filmstrips}")
        return self


class EvaluationCreated(ResponseModel):
    evaluation_id: str
    status: str
    run_dir: str


class _Record(BaseModel):
    """A stored record as the orchestrator answers it: the fields named here are typed,
    every other one is kept (``model_extra``), so a newer orchestrator's fields show."""

    model_config = ConfigDict(extra="allow")


class EpisodeRecord(_Record):
    """``GET /v1/episodes/{id}``: rewritten after every step while ``running``."""

    episode_id: str
    status: str = Field(description="running, completed, failed (with a reason) or interrupted")
    mode: str | None = None
    task: dict[str, Any] | None = None
    init_seed: int | None = None
    success: bool = False
    steps: list[dict[str, Any]] = Field(default_factory=list, description="one record per step: the action "
                                        "executed, the proposal reflection revised, the plan, timings")
    num_steps: int = 0
    reason: str | None = None
    model_versions: dict[str, Any] = Field(default_factory=dict)


class EvaluationRecord(_Record):
    """``GET /v1/evaluations/{id}``: status, and the summary once it ends."""

    evaluation_id: str
    status: str = Field(description="running, completed, failed (with a reason) or interrupted")
    request: dict[str, Any] = Field(default_factory=dict)
    run_dir: str | None = None
    episodes_total: int | None = None
    summary: dict[str, Any] | None = None
    reason: str | None = None
    resumes: int = 0


class DaggerRunStarted(_Record):
    """``POST /v1/dagger/runs``: the run's ``reflectvlm dagger`` process started."""

    run_id: str
    status: str
    run_dir: str | None = None
    pid: int | None = None
    command: str | None = None


class DaggerEvaluationStarted(_Record):
    """``POST /v1/dagger/runs/{id}/evaluations``: its ``reflectvlm dagger-eval`` process started."""

    run_id: str
    status: str
    iterations: list[int] = Field(default_factory=list)
    pid: int | None = None
    command: str | None = None


class DaggerRun(_Record):
    """``GET /v1/dagger/runs/{id}``: the run's state, its iterations' finished phases and its table."""

    run_id: str
    status: str = Field(description="starting, running, completed, failed or interrupted (post the same body "
                                    "again to resume)")
    run_dir: str | None = None
    error: str | None = None
    command: str | None = None
    iterations: dict[str, Any] = Field(default_factory=dict)
    iterations_total: int | None = None
    table: str | None = None
    evaluation: dict[str, Any] | None = None
    log_tail: str | None = None


__all__ += [
    "AVOID_REFUSED_HELP",
    "DEFAULT_HORIZON",
    "MAX_HORIZON",
    "MAX_MCTS_ITERATIONS",
    "MAX_REFLECT_ROUNDS",
    "MAX_STEPS",
    "DaggerEvaluationStarted",
    "DaggerRun",
    "DaggerRunStarted",
    "EpisodeCreated",
    "EpisodeRecord",
    "EpisodeRequest",
    "EvaluationCreated",
    "EvaluationRecord",
    "EvaluationRequest",
]
