"""What the vlm_server routes call: wire requests -> prompts and images -> the model,
and back. No HTTP here: errors are :class:`ActionError` / :class:`ImageError` /
:class:`ModelLoadError`, which the HTTP layer turns into 4xx answers.

* :func:`propose_score_request` / :func:`reflect_score_request` build the
  :class:`ScoreRequest` of a ``/v1/propose`` / ``/v1/reflect`` call: images decoded
  and bounded, history and plan parsed against the board's colours, the paper's
  prompt, every legal action as a candidate.
* :func:`chat_inputs` turns OpenAI chat messages into one prompt with an image
  token where each image was (refusing one over the prompt limit before any image
  is decoded); :func:`chat_score_request` makes a chat with a ``guided_choice`` list
  a :class:`ScoreRequest` (its choices scored as the legal actions are);
  :func:`chat_response` / :func:`chat_chunks` give the answer as one completion or
  as the chunks of a stream, :func:`answer_pieces` cutting its text at token starts.
* :func:`run_batch` is what the batcher runs: the score requests of a batch in one
  forward pass, the :class:`ReadRequest` frames of ``/v1/perceive`` through the vision
  tower together, each :class:`GenerateRequest` (a chat) on its own, so all of them
  wait in the same bounded queue as ``/v1/propose`` and ``/v1/reflect``.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from services.common.actions import ActionError, normalize_action
from services.common.images import ImageError, data_url_to_payload, decode_image
from services.common.schemas import (
    MAX_GUIDED_CHOICE_CHARS,
    MAX_GUIDED_CHOICES,
    MAX_GUIDED_TOTAL_CHARS,
    ActionCandidate,
    ChatChoice,
    ChatChunkChoice,
    ChatCompletionChunk,
    ChatCompletionRequest,
    ChatCompletionResponse,
    ChatDelta,
    ChatImagePart,
    ChatResponseMessage,
    ChatUsage,
    ImagePayload,
    PerceiveRequest,
    PerceiveResponse,
    PieceReading,
    PolicyResponse,
    ProposeRequest,
    ReflectRequest,
)

from . import prompts
from .model import ModelLoadError, PerceptionUnavailable, ScoreRequest, VLMPolicy, candidates_for

DEFAULT_CHAT_TOKENS = 16


class ChatInputError(ValueError):
    """Chat messages this server cannot turn into a prompt (the message says why)."""


class PromptTooLong(ChatInputError):
    """A chat prompt over the server's limit (``chars`` came, ``limit`` allowed)."""

    def __init__(self, chars: int, limit: int) -> None:
        super().__init__(f"the prompt is too long: {chars} characters of user message text, at most {limit} allowed")
        self.chars = chars
        self.limit = limit


WARM_UP_COLORS = ("blue", "red")
WARM_UP_SIDE = 224


# --------------------------------------------------------------------------- inputs


def decode_field(payload: ImagePayload, name: str, max_side: int) -> np.ndarray:
    """Decode one image field; errors name the field."""
    if max(payload.width, payload.height) > max_side:
        raise ImageError(
            f"{name}: image is {payload.width}x{payload.height}, at most {max_side} pixels per side allowed"
        )
    try:
        return decode_image(payload, max_pixels=max_side * max_side)
    except ImageError as exc:
        raise ImageError(f"{name}: {exc}") from exc


def check_actions(texts: Sequence[str], colors: Sequence[str], name: str) -> list[str]:
    """Canonical spellings of ``texts``; an invalid one is an :class:`ActionError`
    naming its position and listing what is valid on this board."""
    out = []
    for i, text in enumerate(texts):
        try:
            out.append(normalize_action(text, colors))
        except ActionError as exc:
            raise ActionError(f"{name}[{i}]: {exc.message}", got=exc.got, valid=exc.valid) from exc
    return out


def propose_score_request(req: ProposeRequest, max_side: int) -> ScoreRequest:
    history = check_actions(req.history, req.colors, "history")
    images = [decode_field(req.goal_image, "goal_image", max_side), decode_field(req.image, "image", max_side)]
    return ScoreRequest(prompts.propose_prompt(history, req.colors), images, candidates_for(req.colors))


def reflect_score_request(req: ReflectRequest, max_side: int) -> ScoreRequest:
    history = check_actions(req.history, req.colors, "history")
    plan = check_actions(req.plan, req.colors, "plan")
    images = [
        decode_field(req.goal_image, "goal_image", max_side),
        decode_field(req.image, "image", max_side),
        decode_field(req.future_image, "future_image", max_side),
    ]
    return ScoreRequest(prompts.reflect_prompt(history, plan, req.colors), images, candidates_for(req.colors))


def warm_up_request(side: int = WARM_UP_SIDE) -> ScoreRequest:
    """A propose on blank images (what start-up and reload run once)."""
    blank = np.zeros((side, side, 3), dtype=np.uint8)
    return ScoreRequest(prompts.propose_prompt([], WARM_UP_COLORS), [blank, blank], candidates_for(WARM_UP_COLORS))


def policy_response(ranked: Sequence[tuple[str, float]], top_k: int | None, model_version: str,
                    latency_s: float) -> PolicyResponse:
    shown = ranked if top_k is None else ranked[:top_k]
    return PolicyResponse(
        action=ranked[0][0],
        candidates=[ActionCandidate(action=a, logprob=lp) for a, lp in shown],
        model_version=model_version,
        latency_ms=round(latency_s * 1000.0, 3),
    )


@dataclass
class ChatInputs:
    prompt: str
    images: list[np.ndarray]
    max_new_tokens: int
    choices: list[str] | None = None  # guided_choice: the answer is the best of these


def chat_inputs(req: ChatCompletionRequest, max_side: int, max_prompt_chars: int | None = None) -> ChatInputs:
    """The text parts of the user messages, in order, with an image token where
    each image part is (parts joined by a space, messages by a newline). Only
    ``data:image/png;base64`` URLs are accepted: nothing is fetched. A prompt whose
    text (image tokens not counted) is longer than ``max_prompt_chars`` is a
    :class:`PromptTooLong`, raised before any image is decoded. The ``guided_choice``
    list is checked first (:func:`chat_choices`)."""
    choices = chat_choices(req)
    messages, image_urls = [], []
    for m_index, message in enumerate(req.messages):
        if message.role != "user" or message.content is None:
            continue
        parts = [message.content] if isinstance(message.content, str) else message.content
        texts = []
        for p_index, part in enumerate(parts):
            where = f"messages[{m_index}].content" + ("" if isinstance(message.content, str) else f"[{p_index}]")
            if isinstance(part, ChatImagePart):
                url = part.image_url.url
                if not url.startswith("data:"):
                    raise ImageError(
                        f"{where}: only 'data:image/png;base64,...' image URLs are accepted (this server fetches "
                        f"nothing from the network), got {url[:60]!r}"
                    )
                image_urls.append((where, url))
                texts.append(prompts.IMAGE_TOKEN)
            else:
                text = part if isinstance(part, str) else part.text
                if prompts.IMAGE_TOKEN in text:
                    raise ChatInputError(
                        f"{where}: text must not contain {prompts.IMAGE_TOKEN!r}; send each image as an "
                        "image_url part where it belongs"
                    )
                texts.append(text)
        messages.append(" ".join(t for t in texts if t))
    prompt = "\n".join(m for m in messages if m)
    if not prompt.strip():
        raise ChatInputError("the messages hold no user text or image: expected at least one user message with content")
    chars = len(prompt) - len(prompts.IMAGE_TOKEN) * len(image_urls)
    if max_prompt_chars is not None and chars > max_prompt_chars:
        raise PromptTooLong(chars, max_prompt_chars)
    images = []
    for where, url in image_urls:
        try:
            payload = data_url_to_payload(url)
        except ImageError as exc:
            raise ImageError(f"{where}: {exc}") from exc
        images.append(decode_field(payload, f"{where}.image_url", max_side))
    max_tokens = req.max_completion_tokens or req.max_tokens or DEFAULT_CHAT_TOKENS
    return ChatInputs(prompt, images, max_tokens, choices)


@dataclass
class GenerateRequest:
    """One chat completion in the batcher's queue: greedy decoding from ``prompt``."""

    prompt: str
    images: list[np.ndarray]
    max_new_tokens: int


GUIDED_CHOICE_EXPECTED = (f"expected a list of 1 to {MAX_GUIDED_CHOICES} distinct strings, each with some text and "
                          f"at most {MAX_GUIDED_CHOICE_CHARS} characters, {MAX_GUIDED_TOTAL_CHARS} in all, "
                          "e.g. [\"pick up red\", \"insert blue\"]")


def check_guided_choice(value: Any, name: str = "guided_choice") -> list[str]:
    """A constrained choice list (vLLM's ``guided_choice``), kept exactly as given;
    anything else is a :class:`ChatInputError` saying what was expected and what came."""
    def refuse(where: str, got: str) -> ChatInputError:
        return ChatInputError(f"{where}: {GUIDED_CHOICE_EXPECTED}; got {got}")

    if not isinstance(value, list):
        got = "a string (put it in a list)" if isinstance(value, str) else f"{type(value).__name__} {value!r:.80}"
        raise refuse(name, got)
    if not value:
        raise refuse(name, "an empty list")
    if len(value) > MAX_GUIDED_CHOICES:
        raise refuse(name, f"{len(value)} choices")
    for i, choice in enumerate(value):
        if not isinstance(choice, str):
            raise refuse(f"{name}[{i}]", f"{type(choice).__name__} {choice!r:.80}")
        if not choice.strip():
            raise refuse(f"{name}[{i}]", f"{choice!r} (no text)")
        if len(choice) > MAX_GUIDED_CHOICE_CHARS:
            raise refuse(f"{name}[{i}]", f"{len(choice)} characters")
    total = sum(len(choice) for choice in value)
    if total > MAX_GUIDED_TOTAL_CHARS:
        raise refuse(name, f"{total} characters in all")
    dupes = sorted({c for c in value if value.count(c) > 1})
    if dupes:
        raise refuse(name, f"{', '.join(repr(c)[:80] for c in dupes[:5])} more than once")
    return list(value)


def chat_choices(req: ChatCompletionRequest) -> list[str] | None:
    """The chat's constrained choice list: ``guided_choice`` or vLLM's newer
    ``structured_outputs.choice`` (checked by :func:`check_guided_choice`); ``None``
    when neither is given (free greedy generation)."""
    guided = None if req.guided_choice is None else check_guided_choice(req.guided_choice)
    structured = req.structured_outputs or {}
    other = sorted(k for k, v in structured.items() if k != "choice" and v is not None)
    if other:
        raise ChatInputError(f"structured_outputs: only 'choice' (a list of strings) is supported, got "
                             f"{', '.join(repr(k) for k in other)}")
    choice = structured.get("choice")
    alternative = None if choice is None else check_guided_choice(choice, "structured_outputs.choice")
    if guided is not None and alternative is not None and guided != alternative:
        raise ChatInputError("guided_choice and structured_outputs.choice differ: send one of them")
    return guided if guided is not None else alternative


def chat_score_request(inputs: ChatInputs) -> ScoreRequest:
    """A chat whose answer must be one of its ``choices`` (``guided_choice``): the same
    constrained scoring as ``/v1/propose``, the chat's prompt and images, the choices
    as the candidates (the answer: the best one, whole; ``max_tokens`` does not cut it)."""
    if not inputs.choices:
        raise ValueError("a chat score request needs the chat's choices (guided_choice)")
    return ScoreRequest(inputs.prompt, inputs.images, list(inputs.choices))


def chat_response(policy: VLMPolicy, prompt: str, content: str, model_version: str) -> ChatCompletionResponse:
    """The chat completion answering ``content`` to ``prompt`` (tokens counted under ``policy``)."""
    prompt_tokens = count_tokens(policy, prompt)
    completion_tokens = count_tokens(policy, content) if content else 0
    return ChatCompletionResponse(
        id=f"chatcmpl-{uuid.uuid4().hex}",
        created=int(time.time()),
        model=model_version,
        choices=[ChatChoice(index=0, message=ChatResponseMessage(content=content), finish_reason="stop")],
        usage=ChatUsage(prompt_tokens=prompt_tokens, completion_tokens=completion_tokens,
                        total_tokens=prompt_tokens + completion_tokens),
    )


def answer_pieces(policy: VLMPolicy, text: str) -> list[str]:
    """``text`` cut where its tokens start (under the policy's tokenizer), so a stream
    sends it token by token; the pieces always join to ``text``. A tokenizer that
    gives no offsets sends it whole."""
    if not text:
        return []
    try:
        offsets = policy.tokenizer(text, add_special_tokens=False, return_offsets_mapping=True)["offset_mapping"]
    except (NotImplementedError, KeyError, TypeError, ValueError):  # a slow tokenizer has no offsets
        return [text]
    starts = [int(start) for start, _ in offsets[1:]]  # text before the second token goes with the first
    cuts = sorted({0, len(text), *(start for start in starts if 0 < start < len(text))})
    return [text[a:b] for a, b in zip(cuts, cuts[1:], strict=False)]


def chat_chunks(response: ChatCompletionResponse, pieces: Sequence[str],
                include_usage: bool = False) -> list[ChatCompletionChunk]:
    """``response`` as the chunks of a stream (OpenAI's chat.completion.chunk): the
    role, one chunk per piece of the content, ``finish_reason``, and with
    ``include_usage`` a last chunk with the usage and no choices."""
    choice = response.choices[0]

    def chunk(delta: ChatDelta | None, finish_reason: str | None = None) -> ChatCompletionChunk:
        choices = [] if delta is None else [ChatChunkChoice(index=choice.index, delta=delta,
                                                            finish_reason=finish_reason)]
        return ChatCompletionChunk(id=response.id, created=response.created, model=response.model, choices=choices,
                                   usage=response.usage if delta is None else None)

    chunks = [chunk(ChatDelta(role="assistant", content=""))]
    chunks += [chunk(ChatDelta(content=piece)) for piece in pieces]
    chunks.append(chunk(ChatDelta(), choice.finish_reason))
    if include_usage:
        chunks.append(chunk(None))
    return chunks


@dataclass
class ReadRequest:
    """One ``/v1/perceive`` frame in the batcher's queue (its answer: the tower's
    reading of every palette colour, ``VLMPolicy.read``)."""

    image: np.ndarray


def read_request(req: PerceiveRequest, max_side: int) -> ReadRequest:
    return ReadRequest(decode_field(req.image, "image", max_side))


def perceive_response(reading: dict[str, dict[str, float]], colors: Sequence[str], model_version: str,
                      latency_s: float) -> PerceiveResponse:
    return PerceiveResponse(readings={c: PieceReading(**reading[c]) for c in colors}, model_version=model_version,
                            latency_ms=round(latency_s * 1000.0, 3))


BATCHED = (ScoreRequest, ReadRequest, GenerateRequest)


def run_batch(policy: VLMPolicy, requests: Sequence[ScoreRequest | ReadRequest | GenerateRequest]) -> list[Any]:
    """What the VLM batcher runs on a batch: every :class:`ScoreRequest` in one
    ``policy.score`` forward pass (its answer: the ranked candidates), every
    :class:`ReadRequest` in one pass of the vision tower (its answer: the reading),
    each :class:`GenerateRequest` on its own (its answer: the generated text), answers
    in the order of ``requests``. A checkpoint that cannot read fails its reads only."""
    unknown = [type(r).__name__ for r in requests if not isinstance(r, BATCHED)]
    if unknown:
        raise TypeError(f"the VLM batcher runs {', '.join(k.__name__ for k in BATCHED)}, got {', '.join(unknown)}")
    answers: list[Any] = [None] * len(requests)
    scored = [i for i, r in enumerate(requests) if isinstance(r, ScoreRequest)]
    if scored:
        for i, ranked in zip(scored, policy.score([requests[i] for i in scored]), strict=True):
            answers[i] = ranked
    reads = [i for i, r in enumerate(requests) if isinstance(r, ReadRequest)]
    if reads:
        try:
            readings: list[Any] = policy.read([requests[i].image for i in reads])
        except PerceptionUnavailable as exc:  # the batcher raises an exception answer for its request only
            readings = [exc] * len(reads)
        for i, reading in zip(reads, readings, strict=True):
            answers[i] = reading
    for i, request in enumerate(requests):
        if isinstance(request, GenerateRequest):
            answers[i] = policy.generate(request.prompt, request.images, request.max_new_tokens)
    return answers


def count_tokens(policy: VLMPolicy, text: str) -> int:
    """Tokens of ``text`` under the policy's tokenizer (an image token counts as one)."""
    return len(policy.tokenizer(text, add_special_tokens=False)["input_ids"])


TORCH_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}


def load_policy(path: str | Path, warm_up: bool = True, device: str | None = "cpu",
                dtype: str = "float32") -> VLMPolicy:
    """Load a checkpoint directory onto ``device`` in ``dtype`` (a name of
    :data:`TORCH_DTYPES`) and (by default) score once on blank images, so a checkpoint
    that loads but cannot score is refused before it serves."""
    if dtype not in TORCH_DTYPES:
        raise ModelLoadError(f"dtype must be one of {sorted(TORCH_DTYPES)}, got {dtype!r}")
    try:
        policy = VLMPolicy.load(path, TORCH_DTYPES[dtype], device)
    except ModelLoadError:
        raise
    except Exception as exc:  # a corrupt file raises whatever its reader raises
        raise ModelLoadError(f"cannot load a checkpoint from {path}: {type(exc).__name__}: {exc}") from exc
    if warm_up:
        try:
            policy.score([warm_up_request()])
        except Exception as exc:
            raise ModelLoadError(f"checkpoint {path} loaded but failed to score: {type(exc).__name__}: {exc}") from exc
    return policy


class LocalPolicy:
    """The VLM role in process: the same validation, prompts and scoring as the
    routes, without HTTP or batching (meets ``orchestrator.clients.PolicyClient``)."""

    def __init__(self, policy: VLMPolicy, max_side: int = 1024) -> None:
        self.policy = policy
        self.max_side = max_side

    @classmethod
    def load(cls, path: str | Path, max_side: int = 1024, device: str | None = "cpu",
             dtype: str = "float32") -> LocalPolicy:
        return cls(load_policy(path, device=device, dtype=dtype), max_side)

    def _answer(self, score_request: ScoreRequest, top_k: int | None) -> PolicyResponse:
        started = time.perf_counter()
        ranked = self.policy.score([score_request])[0]
        return policy_response(ranked, top_k, self.policy.model_version, time.perf_counter() - started)

    def propose(self, request: ProposeRequest) -> PolicyResponse:
        return self._answer(propose_score_request(request, self.max_side), request.top_k)

    def reflect(self, request: ReflectRequest) -> PolicyResponse:
        return self._answer(reflect_score_request(request, self.max_side), request.top_k)

    def perceive(self, request: PerceiveRequest) -> PerceiveResponse:
        started = time.perf_counter()
        reading = self.policy.read([read_request(request, self.max_side).image])[0]
        return perceive_response(reading, request.colors, self.policy.model_version, time.perf_counter() - started)


__all__ = [
    "DEFAULT_CHAT_TOKENS",
    "LocalPolicy",
    "ChatInputError",
    "ChatInputs",
    "GenerateRequest",
    "PerceptionUnavailable",
    "PromptTooLong",
    "ReadRequest",
    "answer_pieces",
    "chat_choices",
    "chat_chunks",
    "chat_inputs",
    "chat_response",
    "chat_score_request",
    "check_actions",
    "check_guided_choice",
    "count_tokens",
    "decode_field",
    "load_policy",
    "perceive_response",
    "policy_response",
    "propose_score_request",
    "read_request",
    "reflect_score_request",
    "run_batch",
    "warm_up_request",
]
