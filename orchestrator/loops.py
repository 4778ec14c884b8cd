"""Where a policy loops: the evaluation episodes that ran to the step limit repeating
a short cycle of actions (a piece picked up and put down again, one insert tried
over and over), replayed in the simulator with the expert asked at their last steps.

A greedy policy that meets the same state with the same recent-action history
proposes the same action again, so these episodes spend their remaining steps in
one cycle; what the expert would do there says which mistake keeps the policy in
it (the wrong piece picked, the right piece put down instead of inserted). The
simulator is deterministic, so the replay meets the recorded states again; a step
whose outcome differs from the record ends that episode's replay (``diverged``).

Pure logic (:func:`loop_episodes`, :func:`classify`, :func:`summarise`) apart from
the replay (:func:`replay_loops`, any :class:`~orchestrator.clients.SimClient`)."""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from services.common.actions import parse_action
from services.common.schemas import TaskSpec

from .clients import SimClient
from .evaluate import markdown_header, markdown_row

LOOP_WINDOW = 10  # the last steps an episode must spend in one cycle
MAX_CYCLE = 2  # distinct actions in that cycle: one repeated, or two alternating
ASKED_STEPS = 4  # the last steps at which the expert is asked
REPLAY_IMAGE_SIZE = (32, 32)  # the replay reads no frame; the physics does not depend on the size
AGREES = "agrees with the expert"


@dataclass(frozen=True)
class LoopStep:
    """One asked step of a looping episode: what the policy did, what the expert would."""
    task_seed: int
    init_seed: int
    index: int
    action: str
    expert: str
    acceptable: tuple[str, ...]

    @property
    def agrees(self) -> bool:
        return self.action == self.expert or self.action in self.acceptable


def at_step_limit(row: dict, max_steps: int) -> bool:
    """Did the episode ``row`` fail by running out of steps?"""
    return not row.get("success") and len(row.get("steps") or []) >= max_steps


def loop_episodes(rows: Iterable[dict], mode: str, max_steps: int, window: int = LOOP_WINDOW) -> list[dict]:
    """The rows of ``mode`` that failed at the step limit with their last ``window``
    actions at most :data:`MAX_CYCLE` distinct ones."""
    if window < 2:
        raise ValueError(f"window must be >= 2 steps (a cycle shows only over several), got {window}")
    loops = []
    for row in rows:
        if row.get("mode") != mode or not at_step_limit(row, max(max_steps, window)):
            continue
        if len({s["action"] for s in row["steps"][-window:]}) <= MAX_CYCLE:
            loops.append(row)
    return loops


def classify(step: LoopStep) -> str:
    """The mistake at ``step`` in words: the policy's verb, the expert's, and whether
    the expert would move the same piece."""
    if step.agrees:
        return AGREES
    mine, theirs = parse_action(step.action), parse_action(step.expert)
    piece = "the same piece" if mine.color == theirs.color else "another piece"
    return f"{mine.verb} where the expert would {theirs.verb} ({piece})"


def replay_loops(rows: Sequence[dict], sim: SimClient, asked: int = ASKED_STEPS) -> dict:
    """Replay each looping row in ``sim`` and ask the expert at its last ``asked``
    steps. Returns the asked steps and the rows whose replay left the record."""
    if asked < 1:
        raise ValueError(f"asked must be >= 1 step, got {asked}")
    asked_steps: list[LoopStep] = []
    diverged: list[dict] = []
    for row in rows:
        task, init_seed, steps = TaskSpec(**row["task"]), int(row["init_seed"]), row["steps"]
        state = sim.reset(task, init_seed, REPLAY_IMAGE_SIZE).state
        first_asked = max(0, len(steps) - asked)
        for index, recorded in enumerate(steps):
            if index >= first_asked:
                expert = sim.expert(task, state)
                asked_steps.append(LoopStep(task.seed, init_seed, index, recorded["action"], expert.action,
                                            tuple(expert.acceptable)))
            out = sim.step(task, state, recorded["action"], REPLAY_IMAGE_SIZE)
            if bool(out.executed) != bool(recorded["executed"]):
                diverged.append({"task_seed": task.seed, "init_seed": init_seed, "step": index,
                                 "recorded": bool(recorded["executed"]), "replayed": bool(out.executed)})
                break
            state = out.state
    return {"asked": asked_steps, "diverged": diverged}


def summarise(rows: Sequence[dict], loops: Sequence[dict], replay: dict, mode: str, max_steps: int) -> dict:
    """The figures of a loop analysis: how many episodes loop, and the asked steps by
    :func:`classify`, most frequent first."""
    of_mode = [r for r in rows if r.get("mode") == mode]
    at_limit = [r for r in of_mode if at_step_limit(r, max_steps)]
    kinds = Counter(classify(s) for s in replay["asked"])
    return {"mode": mode, "episodes": len(of_mode), "at_step_limit": len(at_limit), "looping": len(loops),
            "asked_steps": len(replay["asked"]), "diverged": replay["diverged"],
            "steps_by_kind": dict(kinds.most_common())}


def markdown(summary: dict) -> str:
    lines = [f"{summary['mode']}: {summary['looping']} of {summary['episodes']} episodes loop "
             f"({summary['at_step_limit']} at the step limit); the expert asked at {summary['asked_steps']} of "
             f"their last steps; {len(summary['diverged'])} replay(s) diverged from the record", ""]
    lines += markdown_header(["at the asked step, the policy ...", "steps", "share"])
    total = max(summary["asked_steps"], 1)
    lines += [markdown_row([kind, str(n), f"{100 * n / total:.1f} %"]) for kind, n in summary["steps_by_kind"].items()]
    return "\n".join(lines)
