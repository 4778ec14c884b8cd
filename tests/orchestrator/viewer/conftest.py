"""A real run directory for the viewer's tests: an evaluation of the expert and of
reflect-sim with a tiny VLM in process, frames kept."""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

TASKS = [3, 5]
MAX_STEPS = 25


@pytest.fixture(scope="module")
def run_root(tmp_path_factory, checkpoint):
    """``root/eval-a``: expert and reflect-sim on two boards, frames, filmstrips and videos kept."""
    from orchestrator.evaluate import evaluate
    from orchestrator.planners import create_planner
    from services.sim_worker.simulator import Simulator
    from services.vlm_server.service import LocalPolicy

    root = tmp_path_factory.mktemp("runs")
    sim, policy = Simulator(), LocalPolicy.load(checkpoint)
    evaluate(["expert", "reflect-sim"], TASKS, [0],
             lambda mode: create_planner(mode, sim=sim, policy=policy, horizon=2), lambda: sim, root / "eval-a",
             max_steps=MAX_STEPS, progress=False, filmstrips=len(TASKS), video=True)
    sim.close()
    return root


@pytest.fixture
def live_run(run_root, tmp_path):
    """``make(lines)``: a copy of ``eval-a`` as if its evaluation were running in this
    process with only the first ``lines`` results written; returns (its directory, every
    result line, its plan)."""
    import json
    import shutil

    from orchestrator.viewer.catalog import RUN_PLAN

    def make(lines: int = 1):
        live = tmp_path / "live"
        shutil.copytree(run_root / "eval-a", live)
        rows = (live / "results.jsonl").read_text().splitlines()
        plan = json.loads((live / RUN_PLAN).read_text())
        (live / RUN_PLAN).write_text(json.dumps({**plan, "status": "running", "pid": os.getpid(),
                                                 "host": os.uname().nodename}))
        (live / "results.jsonl").write_text("".join(row + "\n" for row in rows[:lines]))
        return live, rows, plan

    return make
