"""What reflection does in a finished evaluation: replays every episode of a run
directory's ``results.jsonl`` in the in-process simulator (the same task, init seed
and executed actions give the same states) and asks the expert at each step whether
the first proposal and the executed action were acceptable.

    python scripts/audit_reflection.py runs/eval100-x [--mode reflect-sim]

Prints, per mode, the closed-loop accuracy of the executed actions and, for the
modes that reflect, how the reflection's answers split: kept a right proposal,
kept a wrong one, fixed a wrong one, broke a right one, changed a wrong one into
another wrong one. Also the same split for the steps of failed episodes only, and the
cycles: how many episodes come back to an exact earlier frame, and on how many of their
executed steps; and the same for situations (every piece's facts as the simulator
knows them: at its goal, upright, held, misplaced), which a frame need not repeat
(a piece put down elsewhere is a new frame of the same situation).
"""

from __future__ import annotations

import argparse
import json
from collections import Counter, defaultdict
from pathlib import Path

from orchestrator.planners.base import frame_digest
from services.common.schemas import TaskSpec
from services.sim_worker.simulator import Simulator


def classify(proposal_ok: bool, final_ok: bool, changed: bool) -> str:
    if not changed:
        return "kept right" if proposal_ok else "kept wrong"
    if final_ok:
        return "fixed" if not proposal_ok else "right to right"
    return "broke" if proposal_ok else "wrong to wrong"


def situation(expert) -> tuple:
    """Every piece's facts as the simulator knows them (its privileged state)."""
    return tuple(sorted((color, *f.model_dump().values()) for color, f in expert.piece_facts.items()))


def audit(records: list[dict], sim: Simulator) -> dict[str, dict[str, Counter]]:
    """mode -> {"all"/"failed" -> Counter of step classes, plus verb accuracy}."""
    tallies: dict[str, dict[str, Counter]] = defaultdict(lambda: defaultdict(Counter))
    for record in records:
        if record.get("status") != "completed":
            continue
        task = TaskSpec(**record["task"])
        reset = sim.reset(task, record["init_seed"])
        state = reset.state
        outcome = "succeeded" if record["success"] else "failed"
        seen = {frame_digest(reset.image)}
        came_back = came_back_to_situation = False
        situations: set[tuple] = set()
        executed_last = False
        for step in record["steps"]:
            expert = sim.expert(task, state)
            now = situation(expert)
            if executed_last and now in situations:
                tallies[record["mode"]]["cycles"][outcome + " back to a seen situation"] += 1
                came_back_to_situation = True
            situations.add(now)
            acceptable = set(expert.acceptable)
            final = step["action"]
            proposal = step.get("proposed") or final
            cls = classify(proposal in acceptable, final in acceptable, proposal != final)
            verb = expert.action.rsplit(" ", 1)[0] if expert.action != "done" else "done"
            for group in ("all", outcome):
                tallies[record["mode"]][group][cls] += 1
                tallies[record["mode"]][group + " verb total"][verb] += 1
                tallies[record["mode"]][group + " verb right"][verb] += final in acceptable
            result = sim.step(task, state, final)
            state = result.state
            digest = frame_digest(result.image)
            executed_last = result.executed
            if result.executed:
                tallies[record["mode"]]["cycles"][outcome + " executed"] += 1
                if digest in seen:
                    tallies[record["mode"]]["cycles"][outcome + " back to a seen frame"] += 1
                    came_back = True
            seen.add(digest)
        tallies[record["mode"]]["cycles"][outcome + " episodes"] += 1
        tallies[record["mode"]]["cycles"][outcome + " episodes that came back"] += came_back
        tallies[record["mode"]]["cycles"][outcome + " episodes back to a situation"] += came_back_to_situation
    return tallies


def print_report(tallies: dict[str, dict[str, Counter]]) -> None:
    classes = ["kept right", "kept wrong", "fixed", "broke", "wrong to wrong", "right to right"]
    for mode, groups in sorted(tallies.items()):
        print(f"\n## {mode}")
        print("| steps of | steps | executed right | " + " | ".join(classes) + " |")
        print("|---|---|---|" + "---|" * len(classes))
        for group in ("all", "succeeded", "failed"):
            counts = groups.get(group)
            if not counts:
                continue
            total = sum(counts.values())
            right = sum(groups[group + " verb right"].values())
            cells = " | ".join(f"{counts[c]} ({100 * counts[c] / total:.1f} %)" for c in classes)
            print(f"| {group} | {total} | {100 * right / total:.1f} % | {cells} |")
        cycles = groups["cycles"]
        for outcome in ("succeeded", "failed"):
            if cycles[outcome + " episodes"]:
                print(f"\n{outcome}: {cycles[outcome + ' episodes that came back']} of "
                      f"{cycles[outcome + ' episodes']} episodes came back to an exact earlier frame, on "
                      f"{cycles[outcome + ' back to a seen frame']} of {cycles[outcome + ' executed']} executed steps")
                print(f"{outcome}: {cycles[outcome + ' episodes back to a situation']} of "
                      f"{cycles[outcome + ' episodes']} episodes came back to an earlier situation (the "
                      f"simulator's facts of every piece), on {cycles[outcome + ' back to a seen situation']} "
                      f"of {cycles[outcome + ' executed']} executed steps")
        print("\nexecuted right by the expert's verb (all steps):")
        totals, rights = groups["all verb total"], groups["all verb right"]
        for verb in sorted(totals):
            print(f"  {verb}: {rights[verb]}/{totals[verb]} = {100 * rights[verb] / totals[verb]:.1f} %")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run", type=Path, help="an evaluation's run directory (with results.jsonl)")
    parser.add_argument("--mode", action="append", help="only these modes (repeatable)")
    args = parser.parse_args()
    path = args.run / "results.jsonl" if args.run.is_dir() else args.run
    if not path.exists():
        raise SystemExit(f"expected an evaluation run directory with results.jsonl, got {args.run}")
    records = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if args.mode:
        records = [r for r in records if r["mode"] in args.mode]
    sim = Simulator()
    try:
        print_report(audit(records, sim))
    finally:
        sim.close()


if __name__ == "__main__":
    main()
