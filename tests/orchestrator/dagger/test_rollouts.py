"""The learner of a DAgger rollout chooses as the planners do (no retry of an action the
simulator refused at the same state), and every state keeps the expert's label."""

from __future__ import annotations

import json

from orchestrator.dagger.jobs import RolloutJob
from orchestrator.dagger.rollouts import execute_rollout, job_path
from services.sim_worker.simulator import Simulator
from tests.orchestrator.scripted import ScriptedPolicy


def test_the_learner_moves_past_refused_actions_and_the_expert_labels_every_state(tmp_path):
    # board 1000005: green and red start in the board under other pieces; brown can be picked up
    job = RolloutJob(run="r", iteration=1, task_seed=1000005, init_seed=0, checkpoint="scripted",
                     out_dir=str(tmp_path), p=1.0, horizon=2, max_steps=4, image_size=64)
    sim = Simulator(cache_size=1)
    try:
        execute_rollout(job, sim, ScriptedPolicy(lambda req: "put down green"))
    finally:
        sim.close()
    record = json.loads(next((job_path(job) / "episodes").glob("*.json")).read_text())
    steps = record["steps"]
    assert [s["action"] for s in steps] == ["put down green", "pick up green", "pick up red", "pick up brown"]
    assert [s["learner_action"] for s in steps] == [s["action"] for s in steps]
    assert [s["executed"] for s in steps] == [False, False, False, True]
    assert all(s["expert_action"] in s["acceptable"] for s in steps)
