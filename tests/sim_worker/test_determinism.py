"""The sim_worker is a pure function of (task, state, action) (DESIGN.md section 3.1):
two separate worker processes give byte-identical answers, a rollout equals the same
actions stepped one by one, and a reset depends only on (task, init_seed)."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from orchestrator.clients import HttpSimClient  # noqa: E402
from orchestrator.processes import start_service  # noqa: E402
from services.common.schemas import TaskSpec  # noqa: E402
from services.sim_worker.assembly.state import decode_state, text_to_token  # noqa: E402

TASK = TaskSpec(seed=1000005)  # an evaluation board with 5 pieces
INIT_SEED = 7
CHAIN = 4  # expert steps


@pytest.fixture(scope="module")
def workers(tmp_path_factory):
    """Two separate sim-worker processes (A, B), stopped at the end of the module."""
    logs = tmp_path_factory.mktemp("sim-worker-logs")
    started = []
    clients = []
    try:
        for _ in range(2):
            started.append(start_service("sim-worker", log_dir=logs, extra_env={"MUJOCO_GL": "egl"}))
        clients = [HttpSimClient(p.url, retries=0) for p in started]
        yield clients
    finally:
        for client in clients:
            client.close()
        for proc in started:
            proc.stop()


@pytest.fixture(scope="module")
def chain_in_a(workers):
    """Reset, then CHAIN expert steps, all in worker A: [(action, step response)]."""
    a = workers[0]
    start = a.reset(TASK, INIT_SEED)
    state, steps = start.state, []
    for _ in range(CHAIN):
        action = a.expert(TASK, state).action
        out = a.step(TASK, state, action)
        assert out.executed, f"expert action {action!r} was not executed: {out.reason}"
        steps.append((action, out))
        state = out.state
    return start, steps


def test_reset_is_identical_across_workers(workers, chain_in_a):
    a, b = workers
    start_a, _ = chain_in_a
    start_b = b.reset(TASK, INIT_SEED)
    assert text_to_token(start_b.state) == text_to_token(start_a.state)
    assert start_b.image.data == start_a.image.data
    assert start_b.goal_image.data == start_a.goal_image.data
    assert start_b.colors == start_a.colors


def test_expert_chain_alternating_workers_matches_worker_a(workers, chain_in_a):
    start, reference = chain_in_a
    state = start.state
    for i, (ref_action, ref) in enumerate(reference):
        worker = workers[(i + 1) % 2]  # B, A, B, A after A's reset: every step changes process
        action = worker.expert(TASK, state).action
        assert action == ref_action, f"step {i}: expert disagrees across workers"
        out = worker.step(TASK, state, action)
        assert out.executed == ref.executed
        assert text_to_token(out.state) == text_to_token(ref.state), f"step {i}: state differs"
        assert out.image.data == ref.image.data, f"step {i}: image differs"
        assert out.success == ref.success
        state = out.state
    assert decode_state(text_to_token(state)).step == CHAIN


def test_rollout_equals_stepping_one_by_one(workers, chain_in_a):
    a, b = workers
    start, reference = chain_in_a
    actions = [action for action, _ in reference]
    for worker in (a, b):
        out = worker.rollout(TASK, start.state, actions, return_frames=True)
        assert out.executed == [ref.executed for _, ref in reference]
        assert out.reasons == [ref.reason for _, ref in reference]
        assert text_to_token(out.state) == text_to_token(reference[-1][1].state)
        assert out.image.data == reference[-1][1].image.data
        assert out.success == reference[-1][1].success
        assert out.frames is not None and len(out.frames) == len(actions)
        for i, (frame, (_, ref)) in enumerate(zip(out.frames, reference, strict=True)):
            assert frame.data == ref.image.data, f"frame {i} differs from the stepped image"
    # Without frames: the same end.
    out = a.rollout(TASK, start.state, actions)
    assert out.frames is None
    assert text_to_token(out.state) == text_to_token(reference[-1][1].state)
    assert out.image.data == reference[-1][1].image.data


def test_rollout_from_a_middle_state(workers, chain_in_a):
    a, _ = workers
    _, reference = chain_in_a
    out = a.rollout(TASK, reference[0][1].state, [action for action, _ in reference[1:]])
    assert text_to_token(out.state) == text_to_token(reference[-1][1].state)
    assert out.image.data == reference[-1][1].image.data


def test_reset_depends_only_on_init_seed(workers):
    a, _ = workers
    task = TaskSpec(seed=3)
    first = a.reset(task, 11)
    again = a.reset(task, 11)
    assert text_to_token(again.state) == text_to_token(first.state)
    assert again.image.data == first.image.data
    assert again.goal_image.data == first.goal_image.data
    other = a.reset(task, 12)
    assert text_to_token(other.state) != text_to_token(first.state)
    assert decode_state(text_to_token(other.state)).init_seed == 12
    # A different init_seed moves the board and the pieces, not just the recorded seed.
    assert (decode_state(text_to_token(other.state)).physics != decode_state(text_to_token(first.state)).physics).any()
    assert other.image.data != first.image.data
