"""The paper's zero-shot baseline (appendix "Zero-shot VLMs"): any OpenAI-compatible
chat endpoint (GPT-4o, Gemini through a compatible gateway, vLLM, our own
vlm_server's ``/v1/chat/completions``) is asked for the next action with the action
proposal prompt wrapped in the zero-shot instructions, the goal and current images
resized to 336x336, temperature 0.

The answer is free text, so it is read leniently (:func:`parse_answer`); an answer
with no legal action for this board is a spent step (``PlannerDecision.invalid``),
as the paper counts it. With ``choice_field`` set (``REFLECTVLM_ZERO_SHOT_CHOICE_FIELD``)
the request also carries the board's legal actions as a constrained choice list
(vLLM's ``guided_choice`` or ``structured_outputs.choice``, both of which our
vlm_server answers by scoring), so a server that honours it answers a legal action.
Only ``httpx`` is needed at run time.
"""

from __future__ import annotations

import logging
import re
import time
from collections.abc import Mapping, Sequence
from typing import Any

import httpx
import numpy as np
from PIL import Image

from services.common.actions import COLORS, VERBS, ActionError, legal_actions, normalize_action
from services.common.http import REQUEST_ID_HEADER, get_request_id
from services.common.images import decode_image, encode_image, payload_to_data_url
from services.common.schemas import MAX_ACTION_CHARS, ImagePayload
from services.common.settings import load_settings
from services.vlm_server.prompts import IMAGE_TOKEN, propose_prompt

from ..clients import ServiceError
from ..settings import ZeroShotSettings
from .base import Observation, Planner, PlannerDecision, register

logger = logging.getLogger("reflectvlm.zero_shot")

ZERO_SHOT_PREFIX = (
    "You are an intelligent robot equipped with cameras and robotic arms, your primary task is to observe and "
    "interact with the objects on the desktop."
)
ZERO_SHOT_SUFFIX = "You can only output the action, e.g., pick up red. Do not output anything else."
RETRY_STATUSES = frozenset({429, 503})  # "try again later": retried with backoff (Retry-After honoured)
MAX_RETRY_AFTER_S = 30.0
MAX_REASON_CHARS = 300


class ZeroShotError(ServiceError):
    """The zero-shot endpoint refused the request or answered something that is not a
    chat completion (``status`` is the HTTP status when there was one)."""


# --------------------------------------------------------------------------- prompt


def zero_shot_prompt(history: Sequence[str], colors: Sequence[str]) -> str:
    """The paper's zero-shot prompt around the action proposal prompt. Images, in
    order (where the ``<image>`` tokens are): goal, current."""
    return f"{ZERO_SHOT_PREFIX}\n\n{propose_prompt(history, colors)}\n\n{ZERO_SHOT_SUFFIX}"


def resize_image(image: ImagePayload, side: int) -> ImagePayload:
    """``image`` as a ``side`` x ``side`` PNG (bicubic; unchanged when already that size)."""
    if (image.width, image.height) == (side, side):
        return image
    pixels = Image.fromarray(decode_image(image)).resize((side, side), Image.Resampling.BICUBIC)
    return encode_image(np.asarray(pixels, dtype=np.uint8))


def chat_content(prompt: str, images: Sequence[ImagePayload]) -> list[dict[str, Any]]:
    """OpenAI content parts: the prompt's text with each ``<image>`` token replaced by
    the next image as an ``image_url`` data URL (text, image, text, image, text)."""
    texts = prompt.split(IMAGE_TOKEN)
    if len(texts) - 1 != len(images):
        raise ValueError(f"the prompt has {len(texts) - 1} {IMAGE_TOKEN} tokens but {len(images)} images came")
    parts: list[dict[str, Any]] = []
    for i, text in enumerate(texts):
        if text:
            parts.append({"type": "text", "text": text})
        if i < len(images):
            parts.append({"type": "image_url", "image_url": {"url": payload_to_data_url(images[i])}})
    return parts


# --------------------------------------------------------------------------- answer


_NOT_WORD = re.compile(r"[^a-z0-9]+")
_ARTICLES = frozenset({"the", "a", "an"})
_VERB_WORDS: tuple[tuple[str, tuple[str, ...]], ...] = tuple((verb, tuple(verb.split())) for verb in VERBS)


def parse_answer(answer: str, colors: Sequence[str]) -> str:
    """The legal action (canonical text) a free-text answer names, for a board with
    ``colors``; raises :class:`ActionError` when it names none.

    Lenient on purpose: the first non-empty line is taken, lower-cased, punctuation
    and markdown become spaces; then

    1. the whole line as an action (``"Pick up red."``, ``"**insert blue**"``, ``"Done."``);
    2. else the first ``<verb> [the|a|an] <palette colour>`` in the line
       (``"I would pick up the red piece"`` -> ``pick up red``,
       ``"Action: insert blue"`` -> ``insert blue``).

    ``done`` counts only as the whole line ("the task is not done" is no action).
    A colour of the palette that is not on this board is an error, not skipped: the
    model chose an impossible action. Everything goes through the one parser,
    :func:`~services.common.actions.normalize_action`.
    """
    if not isinstance(answer, str):
        raise ActionError(f"the answer must be text, got {type(answer).__name__}", got=repr(answer),
                          valid=legal_actions(colors))
    line = next((ln for ln in answer.lower().splitlines() if ln.strip()), "")
    words = _NOT_WORD.sub(" ", line).split()
    if not words:
        raise ActionError("the answer holds no words: expected one of " + ", ".join(legal_actions(colors)),
                          got=answer, valid=legal_actions(colors))
    try:
        return normalize_action(" ".join(words), colors)
    except ActionError as whole_line:
        first_error = whole_line
    for start in range(len(words)):
        for verb, verb_words in _VERB_WORDS:
            end = start + len(verb_words)
            if tuple(words[start:end]) != verb_words:
                continue
            while end < len(words) and words[end] in _ARTICLES:
                end += 1
            if end < len(words) and words[end] in COLORS:
                return normalize_action(f"{verb} {words[end]}", colors)  # off the board: ActionError
    raise first_error


# --------------------------------------------------------------------------- planner


@register("zero-shot")
class ZeroShotPlanner(Planner):
    """Asks an OpenAI-compatible VLM for the next action, zero-shot."""

    needs = frozenset({"zero_shot"})

    def __init__(self, zero_shot: ZeroShotSettings | None = None, **_: Any):
        self.settings = zero_shot if zero_shot is not None else load_settings(ZeroShotSettings)
        headers = {}
        if self.settings.api_key is not None:
            headers["Authorization"] = f"Bearer {self.settings.api_key.get_secret_value()}"
        self._http = httpx.Client(timeout=self.settings.timeout_s, headers=headers)

    def close(self) -> None:
        self._http.close()

    def request_body(self, obs: Observation) -> dict[str, Any]:
        """The chat completion request for this observation."""
        side = self.settings.image_side
        images = [resize_image(obs.goal_image, side), resize_image(obs.image, side)]
        content = chat_content(zero_shot_prompt(obs.history, obs.colors), images)
        body: dict[str, Any] = {
            "model": self.settings.model,
            "messages": [{"role": "user", "content": content}],
            "temperature": self.settings.temperature,
            "max_tokens": self.settings.max_tokens,
        }
        choices = legal_actions(obs.colors)
        if self.settings.choice_field == "guided_choice":
            body["guided_choice"] = choices
        elif self.settings.choice_field == "structured_outputs":
            body["structured_outputs"] = {"choice": choices}
        return body

    def act(self, obs: Observation) -> PlannerDecision:
        started = time.perf_counter()
        answer, model = self.complete(self.request_body(obs))
        timings = {"vlm": time.perf_counter() - started}
        versions = {"zero_shot": model}
        try:
            action = parse_answer(answer, obs.colors)
        except ActionError as exc:
            reason = f"unparsable answer: {answer.strip()[:80]!r}: {exc.message}"
            return PlannerDecision(action=answer.strip()[:MAX_ACTION_CHARS], timings=timings,
                                   model_versions=versions, invalid=reason[:MAX_REASON_CHARS])
        return PlannerDecision(action=action, timings=timings, model_versions=versions)

    # ------------------------------------------------------------------ transport

    def complete(self, body: dict[str, Any]) -> tuple[str, str]:
        """POST ``body`` to the chat endpoint: ``(answer text, model name)``. Retries
        connection errors, 429 and 503 with exponential backoff; any other error
        status raises :class:`ZeroShotError` naming the endpoint and the status."""
        url = self.settings.chat_url
        headers = {}
        request_id = get_request_id()
        if request_id:
            headers[REQUEST_ID_HEADER] = request_id
        last = "no attempt"
        for attempt in range(self.settings.retries + 1):
            delay = self.settings.backoff_s * 2**attempt
            try:
                resp = self._http.post(url, json=body, headers=headers)
            except (httpx.ConnectError, httpx.RemoteProtocolError, httpx.ReadError, httpx.WriteError) as exc:
                last = f"{type(exc).__name__}: {exc}"
            except httpx.TimeoutException as exc:
                raise ZeroShotError(f"zero-shot VLM endpoint {url} timed out after {self.settings.timeout_s}s: "
                                    f"{type(exc).__name__}") from exc
            else:
                if resp.status_code in RETRY_STATUSES:
                    last = f"{resp.status_code} {resp.text[:200]}"
                    delay = max(delay, _retry_after(resp))
                elif resp.status_code >= 400:
                    raise ZeroShotError(
                        f"zero-shot VLM endpoint {url} answered {resp.status_code} for model "
                        f"{self.settings.model!r}: {resp.text[:500]}", resp.status_code)
                else:
                    return _read_completion(resp, url, self.settings.model)
            if attempt < self.settings.retries:
                logger.warning("zero-shot endpoint %s: %s; retry %d in %.1fs", url, last, attempt + 1, delay)
                time.sleep(delay)
        raise ZeroShotError(f"zero-shot VLM endpoint {url}: gave up after {self.settings.retries + 1} attempts "
                            f"(last: {last})")


def _retry_after(resp: httpx.Response) -> float:
    try:
        return min(MAX_RETRY_AFTER_S, max(0.0, float(resp.headers.get("Retry-After", "0"))))
    except ValueError:  # an HTTP date: not worth parsing for a retry hint
        return 0.0


def _read_completion(resp: httpx.Response, url: str, default_model: str) -> tuple[str, str]:
    """``(content, model)`` of a chat completion; content parts (a list) are joined."""
    try:
        data = resp.json()
        message = data["choices"][0]["message"]
    except (ValueError, KeyError, IndexError, TypeError) as exc:
        raise ZeroShotError(f"zero-shot VLM endpoint {url} answered {resp.status_code} but not a chat completion "
                            f"(expected choices[0].message): {resp.text[:300]}", resp.status_code) from exc
    content = message.get("content") if isinstance(message, Mapping) else None
    if isinstance(content, list):
        content = "".join(p.get("text", "") for p in content if isinstance(p, Mapping))
    model = data.get("model") if isinstance(data, Mapping) else None
    return (content if isinstance(content, str) else ""), (model if isinstance(model, str) and model else
                                                           default_model)


__all__ = [
    "ZERO_SHOT_PREFIX",
    "ZERO_SHOT_SUFFIX",
    "ZeroShotError",
    "ZeroShotPlanner",
    "chat_content",
    "parse_answer",
    "resize_image",
    "zero_shot_prompt",
]
