"""Time per step of the test-time planners, measured in one run: ``propose``,
``reflect-sim`` and ``reflect-diffusion`` (Algorithm 2 with the simulator's and the
dynamics model's futures), each also with more reflection rounds (``MODE:R``), on the
same eval100 boards, as ratios to ``propose`` beside the paper's (Table 2: 13.4 and
24.7 on an A100).

    .venv/bin/python bench/planners.py [--variants propose,reflect-sim,reflect-diffusion,reflect-sim:2]
        [--tasks 4] [--max-steps 15] [--repeats 1] [--checkpoint models/vlm-default]
        [--dynamics-checkpoint models/dynamics-default] [--inference-steps 5]

Everything runs in this process with one torch thread and one episode at a time, so
the figures are the planners' own cost (no HTTP; bench/orchestrator.py measures what
the services add). The variants alternate within each repeat to spread the machine's
noise; the median over repeats is reported. Prints a JSON object and a table: seconds
per step, where they went (vlm, sim, imagination), reflections and revised proposals
per step, episodes solved.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("MUJOCO_GL", "egl")

PAPER_RATIO = {"propose": 1.0, "reflect-sim": 13.4, "reflect-diffusion": 24.7}  # paper Table 2, rounds 1


def parse_variant(text: str) -> tuple[str, int]:
    """``MODE`` or ``MODE:R`` (R reflection rounds, 1 by default)."""
    mode, _, rounds = text.strip().partition(":")
    if rounds and not rounds.isdigit():
        raise SystemExit(f"a variant is MODE or MODE:R with R a whole number of reflection rounds, got {text!r}")
    return mode, int(rounds or 1)


def run_variant(mode: str, rounds: int, tasks: list[int], max_steps: int, roles, inference_steps: int | None) -> dict:
    from orchestrator.episode import run_episode
    from orchestrator.planners import PLANNERS, create_planner
    from services.common.schemas import TaskSpec

    extra = {"reflect_rounds": rounds} if mode.startswith("reflect") else {}
    if mode == "reflect-diffusion" and inference_steps:
        extra["num_inference_steps"] = inference_steps
    planner = create_planner(mode, **roles.planner_roles(PLANNERS[mode].needs | {"sim"}), seed=0, **extra)
    components: dict[str, float] = {}
    steps = revised = reflections = solved = 0
    started = time.perf_counter()
    for seed in tasks:
        record = run_episode(roles.sim(), planner, TaskSpec(seed=seed), 0, max_steps=max_steps)
        steps += record.num_steps
        solved += record.success
        revised += sum(s.proposed is not None for s in record.steps)
        reflections += sum(s.reflections for s in record.steps)
        for name, seconds in record.time_by_component().items():
            components[name] = components.get(name, 0.0) + seconds
    wall = time.perf_counter() - started
    return {"s_per_step": wall / steps, "steps": steps, "solved": solved,
            "revised_per_step": revised / steps, "reflections_per_step": reflections / steps,
            "component_s_per_step": {k: v / steps for k, v in components.items()}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="propose,reflect-sim,reflect-diffusion",
                        help="comma-separated MODE or MODE:R (R reflection rounds)")
    parser.add_argument("--tasks", type=int, default=4, help="the first N tasks of eval100")
    parser.add_argument("--max-steps", type=int, default=15)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--checkpoint", default="models/vlm-default")
    parser.add_argument("--dynamics-checkpoint", default="models/dynamics-default")
    parser.add_argument("--inference-steps", type=int, default=5,
                        help="denoising steps per imagined frame (0: the dynamics model's default)")
    args = parser.parse_args()

    import torch

    from orchestrator.planners import check_modes
    from orchestrator.roles import Roles, RoleSources
    from services.sim_worker.assembly.tasksets import task_set

    variants = [parse_variant(v) for v in args.variants.split(",") if v.strip()]
    check_modes([mode for mode, _ in variants])
    if "propose" not in {mode for mode, _ in variants}:
        raise SystemExit("the ratios are to propose: name it among --variants")
    torch.set_num_threads(1)
    tasks = task_set("eval100")[: args.tasks]
    roles = Roles(RoleSources(checkpoint=args.checkpoint, dynamics_checkpoint=args.dynamics_checkpoint,
                              torch_threads=1, sim_cache_size=8))
    runs: dict[str, list[dict]] = {}
    try:
        for mode, rounds in variants:  # warm each path once (model loading, compiled scenes)
            run_variant(mode, rounds, tasks[:1], 2, roles, args.inference_steps)
        for _ in range(args.repeats):
            for mode, rounds in variants:
                runs.setdefault(f"{mode}:{rounds}", []).append(
                    run_variant(mode, rounds, tasks, args.max_steps, roles, args.inference_steps))
    finally:
        roles.close()
    base = statistics.median(r["s_per_step"] for r in runs["propose:1"])
    rows = {}
    for name, results in runs.items():
        mode, rounds = parse_variant(name)
        last = results[-1]
        per_step = statistics.median(r["s_per_step"] for r in results)
        rows[name] = {
            "mode": mode, "rounds": rounds, "s_per_step": round(per_step, 4), "over_propose": round(per_step / base, 2),
            "paper_over_propose": PAPER_RATIO.get(mode) if rounds == 1 else None,
            "runs_s_per_step": [round(r["s_per_step"], 4) for r in results], "steps": last["steps"],
            "solved": last["solved"], "revised_per_step": round(last["revised_per_step"], 4),
            "reflections_per_step": round(last["reflections_per_step"], 3),
            "component_s_per_step": {k: round(v, 4) for k, v in last["component_s_per_step"].items()},
        }
    report = {"tasks": len(tasks), "max_steps": args.max_steps, "repeats": args.repeats,
              "checkpoint": args.checkpoint, "dynamics_checkpoint": args.dynamics_checkpoint,
              "inference_steps": args.inference_steps or None, "torch_threads": 1, "variants": rows}
    print(json.dumps(report, indent=2))
    print("\n| mode | rounds | s/step | vlm s/step | sim s/step | imagination s/step | / propose | paper / propose "
          "| reflections/step | revised/step | solved | steps |\n|---|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows.values():
        c = row["component_s_per_step"]
        paper = "-" if row["paper_over_propose"] is None else row["paper_over_propose"]
        print(f"| {row['mode']} | {row['rounds']} | {row['s_per_step']:.3f} | {c.get('vlm', 0):.3f} | "
              f"{c.get('sim', 0):.3f} | {c.get('imagination', 0):.3f} | {row['over_propose']:.1f} | {paper} | "
              f"{row['reflections_per_step']:.2f} | {row['revised_per_step']:.3f} | {row['solved']} of {len(tasks)} | "
              f"{row['steps']} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
