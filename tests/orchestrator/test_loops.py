"""Where a policy loops: which episodes count as loops, how an asked step is named,
and the replay in the real simulator (deterministic, so it meets the recorded states)."""

from __future__ import annotations

import json
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from orchestrator.cli import main  # noqa: E402
from orchestrator.loops import AGREES, REPLAY_IMAGE_SIZE, LoopStep, classify, loop_episodes, replay_loops, summarise  # noqa: E402
from services.common.schemas import TaskSpec  # noqa: E402
from services.sim_worker.simulator import Simulator  # noqa: E402


def _row(actions: list[str], success: bool = False, mode: str = "propose") -> dict:
    return {"mode": mode, "task": {"seed": 1}, "init_seed": 0, "success": success,
            "steps": [{"action": a, "executed": True} for a in actions]}


def test_a_loop_is_a_failure_at_the_limit_that_cycles_over_its_last_steps() -> None:
    cycle = ["pick up red", "put down red"] * 6
    repeat = ["insert blue"] * 12
    three = ["pick up red", "put down red", "pick up blue"] * 4
    rows = [_row(cycle), _row(repeat), _row(three), _row(cycle, success=True), _row(cycle[:8]),
            _row(cycle, mode="reflect-sim")]
    assert loop_episodes(rows, "propose", max_steps=12, window=10) == [rows[0], rows[1]]
    assert loop_episodes(rows, "reflect-sim", max_steps=12) == [rows[5]]
    with pytest.raises(ValueError, match="window must be >= 2"):
        loop_episodes(rows, "propose", 12, window=1)


def test_an_asked_step_is_named_by_both_verbs_and_the_piece() -> None:
    def step(action, expert, acceptable=()):
        return LoopStep(1, 0, 3, action, expert, tuple(acceptable))

    assert classify(step("pick up red", "pick up red")) == AGREES
    assert classify(step("pick up red", "pick up blue", ["pick up red"])) == AGREES  # the expert accepts it too
    assert classify(step("pick up red", "pick up blue")) == "pick up where the expert would pick up (another piece)"
    assert classify(step("put down red", "insert red")) == "put down where the expert would insert (the same piece)"


@pytest.fixture(scope="module")
def sim():
    simulator = Simulator(cache_size=1)
    yield simulator
    simulator.close()


def _looping_record(sim, max_steps: int) -> dict:
    """A real episode that picks up the expert's first piece and puts it down again
    until the step limit, as results.jsonl records it."""
    task = TaskSpec(seed=3)
    state = sim.reset(task, 0, REPLAY_IMAGE_SIZE).state
    piece = sim.expert(task, state).action.removeprefix("pick up ")
    steps = []
    for index in range(max_steps):
        action = f"pick up {piece}" if index % 2 == 0 else f"put down {piece}"
        out = sim.step(task, state, action, REPLAY_IMAGE_SIZE)
        steps.append({"action": action, "executed": out.executed})
        state = out.state
    return {"mode": "propose", "task": task.model_dump(), "init_seed": 0, "success": False, "steps": steps}


def test_the_replay_meets_the_recorded_states_and_asks_the_expert(sim) -> None:
    row = _looping_record(sim, max_steps=12)
    assert all(s["executed"] for s in row["steps"])
    loops = loop_episodes([row], "propose", max_steps=12)
    replay = replay_loops(loops, sim, asked=4)
    assert replay["diverged"] == []
    assert [s.index for s in replay["asked"]] == [8, 9, 10, 11]
    assert [s.action for s in replay["asked"]] == [s["action"] for s in row["steps"][-4:]]
    summary = summarise([row], loops, replay, "propose", 12)
    assert summary["looping"] == summary["at_step_limit"] == 1 and summary["asked_steps"] == 4
    assert sum(summary["steps_by_kind"].values()) == 4

    tampered = json.loads(json.dumps(row))
    tampered["steps"][5]["executed"] = False  # a record the simulator does not reproduce
    assert replay_loops([tampered], sim, asked=4)["diverged"] == [
        {"task_seed": 3, "init_seed": 0, "step": 5, "recorded": False, "replayed": True}]


def test_the_command_prints_the_table_and_refuses_what_is_not_an_evaluation(sim, tmp_path, capsys) -> None:
    row = _looping_record(sim, max_steps=12)
    (tmp_path / "results.jsonl").write_text(json.dumps(row) + "\n")
    out = tmp_path / "loops.json"
    assert main(["eval-loops", str(tmp_path), "--max-steps", "12", "--json", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "propose: 1 of 1 episodes loop (1 at the step limit)" in printed and "| steps | share |" in printed
    assert json.loads(out.read_text())["asked_steps"] == 4
    with pytest.raises(SystemExit, match="holds no results.jsonl"):
        main(["eval-loops", str(tmp_path / "nowhere")])
    with pytest.raises(SystemExit, match="no 'reflect-sim' episodes; its modes: propose"):
        main(["eval-loops", str(tmp_path), "--mode", "reflect-sim"])
