"""How fast the episode viewer answers with 1000 episodes in one evaluation.

A run directory of 1000 episodes of 50 steps each (each step with a plan, the
proposal's and the reflection's candidates and timings, as reflect-sim writes them;
the steps' actions from a real expert episode of the simulator, repeated), served by
``reflectvlm view``'s app under uvicorn on loopback and timed over HTTP: the list page,
the evaluation's episodes page (1000 rows), one episode page, its record, a live
status poll, and the first read after results.jsonl grew by one episode.

    .venv/bin/python bench/viewer.py [--episodes 1000] [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import httpx  # noqa: E402

from bench._common import stats_ms  # noqa: E402


def expert_actions() -> list[str]:
    from orchestrator.episode import run_episode
    from orchestrator.planners import create_planner
    from services.common.schemas import TaskSpec
    from services.sim_worker.simulator import Simulator

    sim = Simulator()
    record = run_episode(sim, create_planner("expert", sim=sim), TaskSpec(seed=5), 0)
    sim.close()
    return [s.action for s in record.steps]


def fake_run(out: Path, episodes: int, actions: list[str]) -> None:
    """``episodes`` rows shaped like reflect-sim's, 50 steps each."""
    from orchestrator.evaluate import run_plan, write_run_plan

    out.mkdir(parents=True)
    seeds = list(range(1000000, 1000000 + episodes))
    with open(out / "results.jsonl", "w") as f:
        for i, seed in enumerate(seeds):
            steps = []
            for k in range(50):
                action = actions[k % len(actions)]
                cands = [{"action": action, "prob": 0.71}, {"action": "put down red", "prob": 0.2},
                         {"action": "reorient red", "prob": 0.05}]
                steps.append({"index": k, "action": action, "executed": k % 7 != 3,
                              "reason": None if k % 7 != 3 else "cannot pick up red: blue rests on it in the board",
                              "proposed": "pick up red" if k % 5 == 0 else None,
                              "plan": actions[k % len(actions):][:5], "timings": {"vlm": 0.16, "imagination": 0.07,
                                                                                 "sim": 0.02},
                              "imagined": True, "reflections": 1, "candidates": cands,
                              "reflection_candidates": cands})
            row = {"mode": "reflect-sim", "task": {"seed": seed, "min_pieces": 2, "max_pieces": 8},
                   "init_seed": 0, "status": "completed", "success": i % 2 == 0, "steps": steps, "num_pieces": 5,
                   "colors": ["red", "blue", "green", "yellow", "gray"], "reason": None, "wall_s": 12.3,
                   "model_versions": {"vlm": "vlm-default@bench"}, "num_steps": 50,
                   "time_s": {"vlm": 8.0, "imagination": 3.5, "sim": 1.0}}
            f.write(json.dumps(row) + "\n")
    write_run_plan(out, {**run_plan(["reflect-sim"], seeds, [0], 50, "bench"), "status": "completed"})


def timed(client: httpx.Client, url: str, repeats: int) -> dict:
    times, size = [], 0
    for _ in range(repeats):
        started = time.perf_counter()
        resp = client.get(url)
        times.append(time.perf_counter() - started)
        resp.raise_for_status()
        size = len(resp.content)
    return {**stats_ms(times), "bytes": size}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()

    from bench._common import serve_locally
    from orchestrator.viewer.app import create_viewer_app

    actions = expert_actions()
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "bench-run"
        fake_run(run, args.episodes, actions)
        size_mb = (run / "results.jsonl").stat().st_size / 1e6
        with serve_locally(create_viewer_app(run), run) as base, httpx.Client(base_url=base, timeout=60) as client:
            first = time.perf_counter()
            client.get("/ui").raise_for_status()  # the first read parses results.jsonl
            first_s = time.perf_counter() - first
            episode = "/ui/evaluations/bench-run/episodes/reflect-sim_1000500_0"
            figures = {
                "list page (/ui)": timed(client, "/ui", args.repeats),
                f"episodes page ({args.episodes} rows)": timed(client, "/ui/evaluations/bench-run", args.repeats),
                "episodes page, filtered (failures)": timed(client, "/ui/evaluations/bench-run?outcome=failure",
                                                            args.repeats),
                "episode page (50 steps)": timed(client, episode, args.repeats),
                "episode record.json": timed(client, f"{episode}/record.json", args.repeats),
                "live status poll (no news)": timed(client, f"/ui/evaluations/bench-run/status.json?since="
                                                            f"{args.episodes}", args.repeats),
            }
            with open(run / "results.jsonl") as f:
                line = f.readline()
            row = json.loads(line)
            row["task"]["seed"] = 2000000
            with open(run / "results.jsonl", "a") as f:
                f.write(json.dumps(row) + "\n")
            grown = timed(client, f"/ui/evaluations/bench-run/status.json?since={args.episodes}", 1)
    print(json.dumps({"episodes": args.episodes, "results_jsonl_mb": round(size_mb, 1),
                      "first_read_s": round(first_s, 3), "after_one_more_episode": grown, **figures}, indent=1))
    print(f"\n| page ({args.episodes} episodes, results.jsonl {size_mb:.1f} MB) | median ms | p95 ms | bytes |")
    print("|---|---|---|---|")
    print(f"| first request (parses results.jsonl) | {1000 * first_s:.0f} | - | - |")
    for name, fig in {**figures, "status poll after one more episode": grown}.items():
        print(f"| {name} | {fig['median_ms']} | {fig['p95_ms']} | {fig['bytes']} |")


if __name__ == "__main__":
    main()
