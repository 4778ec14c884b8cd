"""The services' overhead: the same episodes run in process (Simulator + LocalPolicy
in this process) and over HTTP (a sim worker and a VLM server as local processes on
loopback), one after the other, and the ratio of time per step.

    .venv/bin/python bench/orchestrator.py [--mode propose] [--tasks 10] [--max-steps 20]
                                           [--checkpoint models/vlm-default] [--repeats 2]

Both paths use one torch thread and run episodes one at a time, so the difference is
what HTTP adds: JSON, base64 and the loopback round trips (images are PNG-encoded on
both paths, as the simulator returns them). The paths alternate ``--repeats`` times
to spread the machine's noise; the executed actions must be identical on both.
Prints a JSON object and a table.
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


def run(mode: str, tasks: list[int], max_steps: int, sim, policy) -> tuple[float, int, list[list[str]]]:
    from orchestrator.episode import run_episode
    from orchestrator.planners import create_planner
    from services.common.schemas import TaskSpec

    planner = create_planner(mode, sim=sim, policy=policy, seed=0)
    started = time.perf_counter()
    steps, actions = 0, []
    for seed in tasks:
        record = run_episode(sim, planner, TaskSpec(seed=seed), 0, max_steps=max_steps)
        steps += record.num_steps
        actions.append([s.action for s in record.steps])
    return time.perf_counter() - started, steps, actions


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--mode", default="propose")
    parser.add_argument("--tasks", type=int, default=10, help="the first N tasks of eval100")
    parser.add_argument("--max-steps", type=int, default=20)
    parser.add_argument("--checkpoint", default="models/vlm-default")
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()

    import torch

    from orchestrator.clients import HttpPolicyClient, HttpSimClient
    from orchestrator.processes import start_service
    from services.sim_worker.assembly.tasksets import task_set
    from services.sim_worker.simulator import Simulator
    from services.vlm_server.service import LocalPolicy

    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    tasks = task_set("eval100")[: args.tasks]
    local_sim, local_policy = Simulator(), LocalPolicy.load(args.checkpoint)
    env = {"REFLECTVLM_VLM_CHECKPOINT": args.checkpoint, "REFLECTVLM_VLM_TORCH_THREADS": "1"}
    sim_proc = start_service("sim-worker")
    vlm_proc = start_service("vlm-server", extra_env=env, timeout=300)
    http_sim, http_policy = HttpSimClient(sim_proc.url), HttpPolicyClient(vlm_proc.url)
    results: dict[str, list[float]] = {"in-process": [], "http": []}
    actions: dict[str, list] = {}
    steps: dict[str, int] = {}
    try:
        run(args.mode, tasks[:1], 3, local_sim, local_policy)  # warm caches on both paths
        run(args.mode, tasks[:1], 3, http_sim, http_policy)
        for _ in range(args.repeats):
            for name, sim, policy in (("in-process", local_sim, local_policy), ("http", http_sim, http_policy)):
                seconds, n, acts = run(args.mode, tasks, args.max_steps, sim, policy)
                results[name].append(seconds / n)
                steps[name], actions[name] = n, acts
    finally:
        vlm_proc.stop()
        sim_proc.stop()
        local_sim.close()
    per_step = {name: statistics.median(values) for name, values in results.items()}
    report = {
        "mode": args.mode,
        "tasks": len(tasks),
        "steps": steps,
        "same_actions": actions["in-process"] == actions["http"],
        "time_per_step_s": {k: round(v, 4) for k, v in per_step.items()},
        "runs_s_per_step": {k: [round(v, 4) for v in vs] for k, vs in results.items()},
        "http_over_in_process": round(per_step["http"] / per_step["in-process"], 3),
    }
    print(json.dumps(report, indent=2))
    print("\n| path | time per step (ms) | steps |\n|---|---|---|")
    for name in ("in-process", "http"):
        print(f"| {name} | {per_step[name] * 1000:.1f} | {steps[name]} |")
    print(f"\nHTTP / in-process = {report['http_over_in_process']:.3f} (target < 1.10); "
          f"identical actions: {report['same_actions']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
