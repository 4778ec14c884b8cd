"""Statuses and Algorithm 3 on hand-made facts (no physics)."""

from __future__ import annotations

from services.sim_worker.assembly.env import PieceFacts
from services.sim_worker.assembly.expert import decide, piece_statuses, task_status

# blue -> red -> green (blue first); yellow independent.
COLORS = ["red", "blue", "green", "yellow"]
PRED = [frozenset({1}), frozenset(), frozenset({0}), frozenset()]
SUCC = [frozenset({2}), frozenset({0}), frozenset(), frozenset()]


def facts(at_goal=(), lying=(), held=None, misplaced=()):
    return [PieceFacts(i in at_goal, i not in lying, i == held, i in misplaced) for i in range(4)]


def test_statuses_follow_the_dependency_graph():
    assert piece_statuses(facts(), PRED, SUCC) == ["BLOCKED_P", "READY", "BLOCKED_P", "READY"]
    assert piece_statuses(facts(at_goal={1}), PRED, SUCC) == ["READY", "DONE", "BLOCKED_P", "READY"]
    # red in before blue: red blocks blue.
    assert piece_statuses(facts(at_goal={0}), PRED, SUCC) == ["BAD_B", "BLOCKED_S", "BLOCKED_P", "READY"]
    assert piece_statuses(facts(lying={3}), PRED, SUCC)[3] == "BAD_D"
    assert piece_statuses(facts(misplaced={3}), PRED, SUCC)[3] == "BAD_B"


def test_task_status():
    assert task_status(["DONE"] * 3) == "DONE"
    assert task_status(["DONE", "BAD_D"]) == "READY"
    assert task_status(["BAD_B", "BLOCKED_S"]) == "BAD_B"


def test_empty_hand_picks_any_ready_piece_in_palette_order():
    decision = decide(COLORS, facts(), PRED, SUCC, None)
    assert decision.acceptable == ["pick up blue", "pick up yellow"]
    assert decision.action == "pick up blue"
    assert decision.task_status == "READY"


def test_bad_b_removes_the_topmost_blocker_first():
    # red and green in, blue missing: green sits on red, so green comes out first.
    decision = decide(COLORS, facts(at_goal={0, 2}, lying={3}, misplaced=()), PRED, SUCC, None)
    assert decision.task_status == "READY"  # yellow lies down: READY outranks BAD_B
    assert decision.acceptable == ["pick up yellow"]
    decision = decide(COLORS, facts(at_goal={0, 2, 3}), PRED, SUCC, None)
    assert decision.task_status == "BAD_B"
    assert decision.acceptable == ["pick up green"]


def test_piece_in_hand():
    assert decide(COLORS, facts(held=1), PRED, SUCC, 1).action == "insert blue"
    assert decide(COLORS, facts(held=1, lying={1}), PRED, SUCC, 1).action == "reorient blue"
    assert decide(COLORS, facts(held=0), PRED, SUCC, 0).action == "put down red"  # blue not in yet
    assert decide(COLORS, facts(held=1, at_goal={0}), PRED, SUCC, 1).action == "put down blue"  # red blocks it


def test_done_when_all_in():
    assert decide(COLORS, facts(at_goal={0, 1, 2, 3}), PRED, SUCC, None).action == "done"


def test_abstract_steps_to_goal_match_expert_rollouts_in_the_simulator():
    """The MCTS value's S without physics equals the steps the expert really takes,
    from states a random policy left behind (BAD_B boards, lying pieces, a piece in hand)."""
    import random

    from services.common.actions import legal_actions
    from services.common.schemas import TaskSpec
    from services.sim_worker.simulator import Simulator

    sim = Simulator(cache_size=2)
    try:
        checked = 0
        for seed in (1000005, 1000008):
            task = TaskSpec(seed=seed)
            reset = sim.reset(task, 0)
            rng = random.Random(seed)
            state = reset.state
            for _ in range(5):
                state = sim.step(task, state, rng.choice(legal_actions(reset.colors)), (16, 16)).state
                predicted = sim.expert(task, state).steps_to_goal
                walk, steps, success = state, 0, False
                while not success and steps < 50:
                    result = sim.step(task, walk, sim.expert(task, walk).action, (16, 16))
                    walk, success, steps = result.state, result.success, steps + 1
                assert success and predicted == steps, (seed, predicted, steps)
                checked += 1
        assert checked == 10
    finally:
        sim.close()
