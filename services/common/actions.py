"""The action grammar shared by every service: one parser, one formatter.

The grammar is exactly the paper's::

    pick up <color> | put down <color> | reorient <color> | insert <color> | done

Everything that reads or writes an action (the simulator, the VLM prompts and
constrained decoding, the planners, the data writers) goes through
:func:`parse_action` and :func:`format_action` so there is one spelling of each
action everywhere. This module is pure: it knows nothing about HTTP.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

# The paper's palette, in the canonical order used wherever colours are listed or
# ties are broken (the prompt shows the colour list in this order).
COLORS: tuple[str, ...] = ("blue", "orange", "green", "red", "purple", "brown", "pink", "gray", "yellow")
VERBS: tuple[str, ...] = ("pick up", "put down", "reorient", "insert")
DONE = "done"

# The forms an action can take, for error messages and docs.
ACTION_FORMS: tuple[str, ...] = tuple(f"{verb} <color>" for verb in VERBS) + (DONE,)

_QUOTES = "\"'`"
# Longest verb first so a verb that is a prefix of another can never shadow it.
_VERBS_LONGEST_FIRST: tuple[str, ...] = tuple(sorted(VERBS, key=len, reverse=True))
_COLOR_RANK: dict[str, int] = {color: rank for rank, color in enumerate(COLORS)}


class ActionError(ValueError):
    """An action text that does not fit the grammar, or names an unknown colour.

    ``got`` is what came (the raw text or the offending word) and ``valid`` lists
    what would have been accepted, so an HTTP layer can report both.
    """

    def __init__(self, message: str, *, got: str | None = None, valid: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.message = message
        self.got = got
        self.valid: tuple[str, ...] = tuple(valid)


@dataclass(frozen=True)
class Action:
    """One parsed action. ``verb`` is one of :data:`VERBS` or :data:`DONE`;
    ``color`` is ``None`` exactly when the verb is ``done``."""

    verb: str
    color: str | None = None

    def __post_init__(self) -> None:
        if self.verb == DONE:
            if self.color is not None:
                raise ActionError(f"'{DONE}' takes no colour, got colour {self.color!r}", got=self.color)
            return
        if self.verb not in VERBS:
            raise ActionError(
                f"unknown action verb {self.verb!r}: expected one of {', '.join(repr(v) for v in VERBS + (DONE,))}",
                got=self.verb,
                valid=VERBS + (DONE,),
            )
        if not self.color:
            raise ActionError(f"'{self.verb}' needs a colour: expected '{self.verb} <color>'", got=self.verb)
        if self.color != self.color.strip().lower() or " " in self.color:
            raise ActionError(f"colour must be one lower-case word, got {self.color!r}", got=self.color, valid=COLORS)

    @property
    def is_done(self) -> bool:
        return self.verb == DONE

    def __str__(self) -> str:
        return DONE if self.verb == DONE else f"{self.verb} {self.color}"


def format_action(action: Action | str, color: str | None = None) -> str:
    """The canonical text of an action.

    ``format_action(Action("pick up", "red"))`` and ``format_action("pick up", "red")``
    both give ``"pick up red"``; ``format_action("done")`` gives ``"done"``.
    """
    if isinstance(action, Action):
        if color is not None:
            raise TypeError("format_action(Action, color): the colour is already in the Action")
        return str(action)
    return str(Action(action, color))


def _normalize_text(text: str) -> str:
    """Lower-case, collapse whitespace, drop surrounding quotes and trailing periods."""
    norm = " ".join(text.split()).lower()
    while True:
        before = norm
        norm = norm.rstrip(".").strip()
        if len(norm) >= 2 and norm[0] == norm[-1] and norm[0] in _QUOTES:
            norm = norm[1:-1].strip()
        if norm == before:
            return norm


def _valid_colors(colors: Sequence[str] | None) -> tuple[str, ...]:
    if colors is None:
        return COLORS
    if isinstance(colors, str):
        raise TypeError("colors must be a sequence of colour names, not one string")
    return tuple(c.strip().lower() for c in colors)


def parse_action(text: str, colors: Sequence[str] | None = None) -> Action:
    """Parse one action text into an :class:`Action`.

    Case-insensitive; whitespace is collapsed; surrounding quotes and a trailing
    period are tolerated (``'"Pick up  Red."'`` parses as ``pick up red``).
    ``colors`` restricts the accepted colours (e.g. the colours on this board);
    without it any colour of :data:`COLORS` is accepted.

    Raises :class:`ActionError` (a ``ValueError``) saying what came and listing the
    valid verbs or colours.
    """
    if not isinstance(text, str):
        raise ActionError(f"an action must be text, got {type(text).__name__}", got=repr(text), valid=ACTION_FORMS)
    valid_colors = _valid_colors(colors)
    norm = _normalize_text(text)
    if not norm:
        raise ActionError(
            f"empty action {text!r}: expected one of {', '.join(repr(f) for f in ACTION_FORMS)}",
            got=text,
            valid=ACTION_FORMS,
        )
    if norm == DONE:
        return Action(DONE)
    if norm.startswith(DONE + " "):
        raise ActionError(f"'{DONE}' takes no colour, got {text!r}", got=text, valid=(DONE,))
    for verb in _VERBS_LONGEST_FIRST:
        if norm == verb:
            raise ActionError(
                f"{text!r} names no colour: expected '{verb} <color>' with <color> one of {', '.join(valid_colors)}",
                got=text,
                valid=valid_colors,
            )
        if norm.startswith(verb + " "):
            color = norm[len(verb) + 1 :]
            if color not in valid_colors:
                where = "on this board" if colors is not None else "known"
                raise ActionError(
                    f"unknown colour {color!r} in action {text!r}: the colours {where} are {', '.join(valid_colors)}",
                    got=color,
                    valid=valid_colors,
                )
            return Action(verb, color)
    raise ActionError(
        f"unknown action {text!r}: expected one of {', '.join(repr(f) for f in ACTION_FORMS)} "
        f"(valid verbs: {', '.join(VERBS + (DONE,))})",
        got=text,
        valid=VERBS + (DONE,),
    )


def normalize_action(text: str, colors: Sequence[str] | None = None) -> str:
    """``format_action(parse_action(text, colors))``: the canonical spelling of ``text``."""
    return str(parse_action(text, colors))


def legal_actions(colors: Iterable[str]) -> list[str]:
    """Every action for these colours, in a fixed order: verbs in :data:`VERBS` order,
    for each verb the colours in the order given, then ``done``."""
    if isinstance(colors, str):
        raise TypeError("colors must be a sequence of colour names, not one string")
    cols = [c.strip().lower() for c in colors]
    return [f"{verb} {color}" for verb in VERBS for color in cols] + [DONE]


def sort_colors(colors: Iterable[str]) -> list[str]:
    """The given colours in the canonical :data:`COLORS` order.

    Raises :class:`ActionError` for a colour outside :data:`COLORS`.
    """
    if isinstance(colors, str):
        raise TypeError("colors must be a sequence of colour names, not one string")
    cols = [c.strip().lower() for c in colors]
    unknown = [c for c in cols if c not in _COLOR_RANK]
    if unknown:
        raise ActionError(
            f"unknown colour(s) {', '.join(repr(c) for c in unknown)}: the known colours are {', '.join(COLORS)}",
            got=unknown[0],
            valid=COLORS,
        )
    return sorted(cols, key=_COLOR_RANK.__getitem__)


__all__ = [
    "ACTION_FORMS",
    "COLORS",
    "DONE",
    "VERBS",
    "Action",
    "ActionError",
    "format_action",
    "legal_actions",
    "normalize_action",
    "parse_action",
    "sort_colors",
]
