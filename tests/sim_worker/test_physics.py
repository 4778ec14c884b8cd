"""The physics is real: order, orientation and blocking come from contact in MuJoCo."""

from __future__ import annotations

import numpy as np
import pytest

from services.common.actions import parse_action
from services.sim_worker.assembly.env import AssemblyEnv, TaskConfig
from services.sim_worker.assembly.generator import generate_board


def _chain_board() -> tuple[int, int, int]:
    """A board seed with an edge (p, q) where p has no predecessor and q only p."""
    for seed in range(200):
        board = generate_board(seed)
        for p, q in board.edges:
            if not board.predecessors(p) and board.predecessors(q) == {p}:
                return seed, p, q
    raise AssertionError("no suitable board in seeds 0-199")


SEED, P, Q = _chain_board()


@pytest.fixture()
def env() -> AssemblyEnv:
    env = AssemblyEnv(TaskConfig(seed=SEED))
    env.reset(0, (64, 64))
    return env


def arrange(env: AssemblyEnv, at_goal: set[int], lying: set[int] = frozenset()) -> None:
    """Pieces in ``at_goal`` in the board, every other piece on its table spot
    (upright unless in ``lying``), then let everything settle."""
    env.release()
    for i in range(env.n):
        if i in at_goal:
            env.set_piece_pose(i, *env.goal_pose(i))
        else:
            env._place_on_table(i, env.state.homes[i], i in lying, 1.0)
    env.step_physics(100)


def act(env: AssemblyEnv, text: str):
    return env.apply(parse_action(text, env.colors))


def test_wrong_order_insertion_is_stopped_by_contact(env):
    arrange(env, at_goal={Q})
    p, q = env.colors[P], env.colors[Q]
    assert act(env, f"pick up {p}").executed
    outcome = act(env, f"insert {p}")
    assert outcome.executed and "stopped by contact" in outcome.reason
    goal_z = env.goal_pose(P)[0][2]
    assert env.piece_pose(P)[0][2] - goal_z > 0.005, "the predecessor must not pass through its successor"
    assert env.is_at_goal(Q), "the blocking piece stays in place"
    assert env.held_index == P, "a blocked insertion keeps the piece in hand"
    assert env.expert().piece_status[q] == "BAD_B"


def test_lying_piece_must_be_reoriented_before_insertion(env):
    arrange(env, at_goal=set(), lying={P})
    p = env.colors[P]
    assert not env.is_upright(P)
    assert env.expert().piece_status[p] == "BAD_D"
    act(env, f"pick up {p}")
    outcome = act(env, f"insert {p}")
    assert outcome.reason is not None and not env.is_at_goal(P)
    assert env.expert().action == f"reorient {p}"
    assert act(env, f"reorient {p}").reason is None
    assert env.is_upright(P) and env.held_index == P
    assert act(env, f"insert {p}").reason is None
    assert env.is_at_goal(P)


def test_successor_first_makes_bad_b_and_the_expert_recovers(env):
    arrange(env, at_goal=set())
    p, q = env.colors[P], env.colors[Q]
    act(env, f"pick up {q}")
    assert act(env, f"insert {q}").reason is None, "a successor goes in when its predecessor is missing"
    statuses = env.expert().piece_status
    assert statuses[q] == "BAD_B" and statuses[p] == "BLOCKED_S"
    for _ in range(40):
        decision = env.expert()
        if decision.action == "done":
            break
        act(env, decision.action)
    assert env.success()


def test_broken_precondition_spends_the_step_and_moves_nothing(env):
    arrange(env, at_goal=set())
    before = env.data.qpos.copy()
    step = env.state.step
    outcome = act(env, f"insert {env.colors[P]}")
    assert not outcome.executed and "empty" in outcome.reason
    assert env.state.step == step + 1
    np.testing.assert_array_equal(env.data.qpos, before)
    act(env, f"pick up {env.colors[P]}")
    held = act(env, f"pick up {env.colors[Q]}")
    assert not held.executed and "already holds" in held.reason


def test_failure_rate_makes_seeded_random_failures():
    env = AssemblyEnv(TaskConfig(seed=SEED, failure_rate=1.0))
    env.reset(0, (64, 64))
    arrange(env, at_goal=set())
    outcome = act(env, f"pick up {env.colors[P]}")
    assert outcome.executed and "random failure" in outcome.reason
    assert env.held_index is None
