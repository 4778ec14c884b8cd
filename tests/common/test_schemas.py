from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from services.common.images import encode_image
from services.common.schemas import (
    DescribeRequest,
    DescribeResponse,
    ErrorResponse,
    ExpertRequest,
    ExpertResponse,
    PieceInfo,
    ResetRequest,
    ResetResponse,
    RolloutRequest,
    RolloutResponse,
    StepRequest,
    StepResponse,
    TaskSpec,
    image_size_wh,
)

IMG = encode_image(np.zeros((16, 16, 3), np.uint8))


def test_task_spec_defaults() -> None:
    task = TaskSpec(seed=3)
    assert task.model_dump() == {
        "seed": 3,
        "min_pieces": 2,
        "max_pieces": 8,
        "failure_rate": 0.0,
        "generator_version": 1,
    }


@pytest.mark.parametrize(
    "fields",
    [
        {"seed": -1},
        {"seed": 0, "min_pieces": 1},
        {"seed": 0, "max_pieces": 9},
        {"seed": 0, "min_pieces": 5, "max_pieces": 4},
        {"seed": 0, "failure_rate": 1.5},
        {"seed": 0, "failure_rate": -0.1},
        {"seed": 0, "generator_version": 0},
        {"seed": 0, "sed": 1},
        {},
    ],
)
def test_task_spec_rejects(fields: dict) -> None:
    with pytest.raises(ValidationError):
        TaskSpec(**fields)


def test_task_spec_ordering_message() -> None:
    with pytest.raises(ValidationError, match=r"max_pieces \(4\) must be >= min_pieces \(5\)"):
        TaskSpec(seed=0, min_pieces=5, max_pieces=4)


def test_task_spec_is_hashable_cache_key() -> None:
    a = TaskSpec(seed=1, min_pieces=3)
    b = TaskSpec.model_validate({"seed": 1, "min_pieces": 3})
    assert a == b and hash(a) == hash(b)
    assert {a: "board"}[b] == "board"
    assert TaskSpec(seed=2) != a


@pytest.mark.parametrize(
    "model, body",
    [
        (ResetRequest, {"task": {"seed": 0}, "init_seed": 0}),
        (StepRequest, {"task": {"seed": 0}, "state": "AAAA", "action": "done"}),
        (RolloutRequest, {"task": {"seed": 0}, "state": "AAAA", "actions": ["done"]}),
        (ExpertRequest, {"task": {"seed": 0}, "state": "AAAA"}),
        (DescribeRequest, {"task": {"seed": 0}}),
    ],
)
def test_requests_forbid_extra(model, body: dict) -> None:
    model.model_validate(body)
    with pytest.raises(ValidationError, match="extra"):
        model.model_validate({**body, "bogus": 1})
    with pytest.raises(ValidationError, match="extra"):
        model.model_validate({**body, "task": {"seed": 0, "bogus": 1}})


def test_image_size_forms() -> None:
    base = {"task": {"seed": 0}, "init_seed": 0}
    assert ResetRequest.model_validate(base).image_size is None
    assert ResetRequest.model_validate({**base, "image_size": 64}).image_size == 64
    assert ResetRequest.model_validate({**base, "image_size": [64, 32]}).image_size == (64, 32)
    for bad in (15, 1025, [64], [64, 32, 3], [8, 64], "big"):
        with pytest.raises(ValidationError):
            ResetRequest.model_validate({**base, "image_size": bad})


def test_image_size_wh() -> None:
    assert image_size_wh(None, 224) == (224, 224)
    assert image_size_wh(None, (64, 32)) == (64, 32)
    assert image_size_wh(48, 224) == (48, 48)
    assert image_size_wh([64, 32], 224) == (64, 32)


def test_request_bounds() -> None:
    task = {"seed": 0}
    with pytest.raises(ValidationError):
        ResetRequest.model_validate({"task": task, "init_seed": -1})
    with pytest.raises(ValidationError):
        StepRequest.model_validate({"task": task, "state": "", "action": "done"})
    with pytest.raises(ValidationError):
        StepRequest.model_validate({"task": task, "state": "AAAA", "action": "x" * 201})
    with pytest.raises(ValidationError):
        RolloutRequest.model_validate({"task": task, "state": "AAAA", "actions": []})
    with pytest.raises(ValidationError):
        RolloutRequest.model_validate({"task": task, "state": "AAAA", "actions": ["done"] * 51})
    assert (
        RolloutRequest.model_validate({"task": task, "state": "AAAA", "actions": ["done"] * 50}).return_frames is False
    )


def test_image_payload_format_fixed() -> None:
    body = IMG.model_dump()
    assert body["format"] == "png"
    with pytest.raises(ValidationError):
        type(IMG).model_validate({**body, "format": "jpeg"})
    with pytest.raises(ValidationError):
        type(IMG).model_validate({**body, "width": 0})


def test_responses_round_trip_and_tolerate_new_fields() -> None:
    pieces = [PieceInfo(color="red", kind="brick", index=0, num_voxels=12), PieceInfo(color="blue", kind="peg")]
    reset = ResetResponse(state="S", goal_image=IMG, image=IMG, colors=["red", "blue"], pieces=pieces)
    again = ResetResponse.model_validate_json(reset.model_dump_json())
    assert again == reset and again.info == {}
    # an older client parsing a newer server's response ignores unknown fields
    assert ResetResponse.model_validate({**reset.model_dump(), "new_field": 1}) == reset
    # PieceInfo stays open for service-specific fields
    assert PieceInfo.model_validate({"color": "red", "kind": "brick", "height": 3}).model_dump()["height"] == 3

    step = StepResponse(state="S", image=IMG, executed=False, reason="hand is empty", success=False)
    assert StepResponse.model_validate_json(step.model_dump_json()) == step
    roll = RolloutResponse(state="S", image=IMG, executed=[True, False], reasons=[None, "blocked"], success=False)
    assert roll.frames is None
    expert = ExpertResponse(
        action="pick up red", acceptable=["pick up red"], piece_status={"red": "READY"}, task_status="READY"
    )
    assert ExpertResponse.model_validate_json(expert.model_dump_json()) == expert
    desc = DescribeResponse(
        seed=1,
        colors=["red", "blue"],
        board_color="gray",
        pieces=pieces,
        edges=[("red", "blue")],
        board_size=[10, 10, 4],
        depth=2,
        generator_version=1,
    )
    assert DescribeResponse.model_validate_json(desc.model_dump_json()).edges == [("red", "blue")]
    assert ErrorResponse(error="x").model_dump() == {"error": "x", "detail": None, "request_id": None}


def test_task_spec_refuses_an_unsupported_generator_version_listing_the_supported_ones() -> None:
    from services.sim_worker.assembly.generator import SUPPORTED_GENERATOR_VERSIONS

    assert TaskSpec(seed=0, generator_version=SUPPORTED_GENERATOR_VERSIONS[0]).generator_version == 1
    listed = ", ".join(str(v) for v in SUPPORTED_GENERATOR_VERSIONS)
    for bad in (0, 2, 99):
        with pytest.raises(ValidationError, match=rf"generator_version {bad} is not supported.*supported: {listed}"):
            TaskSpec(seed=0, generator_version=bad)
    schema = TaskSpec.model_json_schema()["properties"]["generator_version"]
    assert schema["enum"] == list(SUPPORTED_GENERATOR_VERSIONS)


def test_seeds_are_bounded_by_what_the_state_token_carries() -> None:
    from services.sim_worker.assembly.state import MAX_SEED

    assert MAX_SEED == 2**63 - 1
    top = ResetRequest.model_validate({"task": {"seed": MAX_SEED}, "init_seed": MAX_SEED})
    assert top.init_seed == top.task.seed == MAX_SEED
    for body in ({"task": {"seed": 0}, "init_seed": MAX_SEED + 1}, {"task": {"seed": 0}, "init_seed": 2**64},
                 {"task": {"seed": MAX_SEED + 1}, "init_seed": 0}):
        with pytest.raises(ValidationError, match=f"less than or equal to {MAX_SEED}"):
            ResetRequest.model_validate(body)


@pytest.mark.parametrize("value", [float("nan"), float("inf"), float("-inf")])
def test_requests_refuse_non_finite_numbers(value) -> None:
    with pytest.raises(ValidationError, match="finite number"):
        TaskSpec(seed=0, failure_rate=value)
