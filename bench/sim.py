"""Simulator speed: time per primitive (by kind, including the render), render time,
reset time and expert episode time, in process on this machine.

    .venv/bin/python bench/sim.py [--tasks eval100] [--init-seed 0] [--image-size 224]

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

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from services.common.actions import parse_action  # noqa: E402
from services.sim_worker.assembly.env import AssemblyEnv, TaskConfig  # noqa: E402
from services.sim_worker.assembly.tasksets import task_set  # noqa: E402


def stats(values: list[float]) -> dict:
    ms = np.array(values) * 1000
    return {"n": len(values), "median_ms": round(float(np.median(ms)), 2),
            "p95_ms": round(float(np.percentile(ms, 95)), 2)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", default="eval100")
    parser.add_argument("--init-seed", type=int, default=0)
    parser.add_argument("--image-size", type=int, default=224)
    args = parser.parse_args()
    size = (args.image_size, args.image_size)
    primitive, render, reset, episode, build = {}, [], [], [], []
    successes, steps = 0, []
    seeds = task_set(args.tasks)
    for seed in seeds:
        t0 = time.perf_counter()
        env = AssemblyEnv(TaskConfig(seed=seed))
        build.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        env.reset(args.init_seed, size)
        reset.append(time.perf_counter() - t0)
        t_episode = time.perf_counter()
        for _ in range(50):
            decision = env.expert()
            if decision.action == "done":
                break
            t0 = time.perf_counter()
            env.apply(parse_action(decision.action, env.colors))
            t1 = time.perf_counter()
            env.render(size)
            t2 = time.perf_counter()
            render.append(t2 - t1)
            primitive.setdefault(decision.action.rsplit(" ", 1)[0], []).append(t2 - t0)
        episode.append(time.perf_counter() - t_episode)
        successes += env.success()
        steps.append(env.state.step)
        env.close()
    every = [t for ts in primitive.values() for t in ts]
    result = {
        "tasks": args.tasks,
        "init_seed": args.init_seed,
        "image_size": args.image_size,
        "primitive_incl_render": {"all": stats(every), **{k: stats(v) for k, v in sorted(primitive.items())}},
        "render": stats(render),
        "reset_incl_goal_and_first_render": stats(reset),
        "scene_build_compile": stats(build),
        "expert_episode": stats(episode),
        "expert_success": f"{successes}/{len(seeds)}",
        "expert_steps_mean": round(statistics.fmean(steps), 2),
    }
    print(json.dumps(result, indent=2))
    print("\n| measure | n | median ms | p95 ms |\n|---|---|---|---|")
    rows = [(f"primitive {k}", v) for k, v in result["primitive_incl_render"].items()]
    rows += [("render", result["render"]), ("reset", result["reset_incl_goal_and_first_render"]),
             ("scene build", result["scene_build_compile"]), ("expert episode", result["expert_episode"])]
    for name, s in rows:
        print(f"| {name} | {s['n']} | {s['median_ms']} | {s['p95_ms']} |")
    print(f"\nexpert success {result['expert_success']}, mean steps {result['expert_steps_mean']}")


if __name__ == "__main__":
    main()
