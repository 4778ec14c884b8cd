from __future__ import annotations

import pytest

from services.common.actions import (
    ACTION_FORMS,
    COLORS,
    DONE,
    VERBS,
    Action,
    ActionError,
    format_action,
    legal_actions,
    normalize_action,
    parse_action,
    sort_colors,
)


def test_constants_keep_their_order() -> None:
    assert COLORS == ("blue", "orange", "green", "red", "purple", "brown", "pink", "gray", "yellow")
    assert VERBS == ("pick up", "put down", "reorient", "insert")
    assert DONE == "done"
    assert ACTION_FORMS == ("pick up <color>", "put down <color>", "reorient <color>", "insert <color>", "done")


@pytest.mark.parametrize("text", legal_actions(COLORS))
def test_every_legal_action_round_trips(text: str) -> None:
    action = parse_action(text)
    assert str(action) == text
    assert format_action(action) == text
    assert parse_action(str(action)) == action
    assert parse_action(text, colors=COLORS) == action


def test_parse_fields() -> None:
    assert parse_action("pick up red") == Action("pick up", "red")
    assert parse_action("done") == Action(DONE, None)
    assert parse_action("done").is_done
    assert not parse_action("insert blue").is_done


@pytest.mark.parametrize(
    "text",
    [
        "Pick Up Red",
        "  pick   up\tred  ",
        "pick up red.",
        '"pick up red"',
        "'pick up red.'",
        '"Pick up red".',
        "`pick up red`",
        "PICK UP RED...",
    ],
)
def test_tolerant_spellings(text: str) -> None:
    assert parse_action(text) == Action("pick up", "red")


def test_done_tolerant() -> None:
    assert parse_action(" Done. ") == Action(DONE)
    assert parse_action('"DONE"') == Action(DONE)


def test_unknown_verb_lists_valid_verbs() -> None:
    with pytest.raises(ActionError) as info:
        parse_action("grab red")
    msg = str(info.value)
    assert "'grab red'" in msg
    for verb in VERBS + (DONE,):
        assert verb in msg
    assert info.value.got == "grab red"
    assert set(info.value.valid) == set(VERBS + (DONE,))
    assert isinstance(info.value, ValueError)


def test_unknown_colour_lists_valid_colours() -> None:
    with pytest.raises(ActionError) as info:
        parse_action("insert teal")
    msg = str(info.value)
    assert "'teal'" in msg
    for color in COLORS:
        assert color in msg
    assert info.value.got == "teal"
    assert info.value.valid == COLORS


def test_colour_not_on_board() -> None:
    board = ["red", "blue"]
    assert parse_action("insert Red", colors=board) == Action("insert", "red")
    with pytest.raises(ActionError) as info:
        parse_action("insert green", colors=board)
    msg = str(info.value)
    assert "'green'" in msg and "red" in msg and "blue" in msg
    assert "yellow" not in msg
    assert info.value.valid == ("red", "blue")


def test_done_with_colour_rejected() -> None:
    with pytest.raises(ActionError, match="takes no colour"):
        parse_action("done red")
    with pytest.raises(ActionError, match="takes no colour"):
        Action(DONE, "red")


@pytest.mark.parametrize("text", ["pick up", "insert", "reorient  ."])
def test_missing_colour(text: str) -> None:
    with pytest.raises(ActionError, match="names no colour") as info:
        parse_action(text)
    assert "blue" in str(info.value)


@pytest.mark.parametrize("text", ["", "   ", ".", '""'])
def test_empty(text: str) -> None:
    with pytest.raises(ActionError, match="empty action"):
        parse_action(text)


@pytest.mark.parametrize("text", ["pick up red blue", "pick upred", "pickup red", "insert red, then done"])
def test_malformed(text: str) -> None:
    with pytest.raises(ActionError):
        parse_action(text)


def test_not_text() -> None:
    with pytest.raises(ActionError, match="must be text"):
        parse_action(3)  # type: ignore[arg-type]


def test_action_validates() -> None:
    with pytest.raises(ActionError, match="unknown action verb"):
        Action("grab", "red")
    with pytest.raises(ActionError, match="needs a colour"):
        Action("insert")
    with pytest.raises(ActionError, match="lower-case"):
        Action("insert", "Red")


def test_format_action_from_parts() -> None:
    assert format_action("put down", "blue") == "put down blue"
    assert format_action(DONE) == "done"
    with pytest.raises(TypeError):
        format_action(Action("insert", "red"), "blue")


def test_normalize_action() -> None:
    assert normalize_action(' "Reorient  Gray." ') == "reorient gray"


def test_legal_actions_order() -> None:
    assert legal_actions(["red", "blue"]) == [
        "pick up red",
        "pick up blue",
        "put down red",
        "put down blue",
        "reorient red",
        "reorient blue",
        "insert red",
        "insert blue",
        "done",
    ]
    assert legal_actions([]) == ["done"]
    assert len(legal_actions(COLORS)) == 4 * len(COLORS) + 1
    with pytest.raises(TypeError):
        legal_actions("red")


def test_sort_colors() -> None:
    assert sort_colors(["yellow", "red", "Blue"]) == ["blue", "red", "yellow"]
    assert sort_colors(reversed(COLORS)) == list(COLORS)
    with pytest.raises(ActionError, match="'teal'") as info:
        sort_colors(["red", "teal"])
    assert "blue" in str(info.value)


def test_action_is_hashable_and_frozen() -> None:
    a = parse_action("insert red")
    assert {a: 1}[Action("insert", "red")] == 1
    with pytest.raises(AttributeError):
        a.color = "blue"  # type: ignore[misc]
