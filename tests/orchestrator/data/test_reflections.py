"""Counterfactual reflection examples: states replayed from a collected dataset, the
policy's K best first actions each imagined H steps in the simulator, every example
labelled with the expert's action; resumable; hard-example selection."""

from __future__ import annotations

import json

import pytest

from orchestrator.cli import main
from orchestrator.data.reflections import LLAVA_FILE, ReflectionRequest, collect_reflections
from services.common.schemas import TaskSpec
from services.sim_worker.simulator import Simulator
from services.vlm_server.prompts import plan_in_prompt
from services.vlm_server.train import load_examples
from tests.orchestrator.scripted import ScriptedPolicy


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    out = tmp_path_factory.mktemp("expert")
    assert main(["collect", "--tasks", "seeds:3-4", "--inits", "1", "--image-size", "64", "--workers", "1",
                 "--quiet", "--out", str(out)]) == 0
    return out


@pytest.fixture(scope="module")
def sim():
    simulator = Simulator(cache_size=2, default_image_size=(64, 64))
    yield simulator
    simulator.close()


def first_color_picker(req):
    return "pick up " + req.colors[0]


def test_k_plans_per_state_imagined_from_the_replayed_state_labelled_by_the_expert(source, sim, tmp_path):
    request = ReflectionRequest(source=source, out_dir=tmp_path / "refl", states=3, candidates=2, horizon=2)
    manifest = collect_reflections(request, sim, ScriptedPolicy(first_color_picker), progress=False)
    rows = json.loads((tmp_path / "refl" / LLAVA_FILE).read_text())
    assert manifest["states"] == 3 and manifest["examples"] == len(rows) == 6
    episodes = {(e["task"]["seed"], e["init_seed"]): e
                for e in (json.loads(p.read_text()) for p in (source / "episodes").glob("*.json"))}
    for row in rows:
        step = episodes[(row["task"], row["init_seed"])]["steps"][row["t"]]
        assert row["kind"] == "reflect" and row["conversations"][1]["value"] == step["expert_action"]
        assert row["acceptable"] == step["acceptable"]
        plan = plan_in_prompt(row["conversations"][0]["value"])
        assert 1 <= len(plan) <= 2
        assert row["first_right"] == (plan[0] in step["acceptable"])
    # the current frame is the replayed state's: the source's own frame t, pixel for pixel
    from PIL import Image
    row = rows[0]
    replayed = Image.open(tmp_path / "refl" / row["image"][1])
    recorded = Image.open(source / "frames" / f"{row['task']}_{row['init_seed']}" / f"{row['t']:03d}.png")
    assert replayed.tobytes() == recorded.tobytes()
    # the future is where the plan leads in the simulator
    task = TaskSpec(seed=row["task"])
    state = sim.reset(task, row["init_seed"]).state
    for action in [s["action"] for s in episodes[(row["task"], row["init_seed"])]["steps"][: row["t"]]]:
        state = sim.step(task, state, action).state
    future = sim.rollout(task, state, plan_in_prompt(rows[0]["conversations"][0]["value"])).image
    assert Image.open(tmp_path / "refl" / row["image"][2]).tobytes() == _decoded(future)
    # train-vlm reads the dataset, and each example finds the perception labels of its state
    examples = load_examples([tmp_path / "refl"])
    assert len(examples) == 6 and all((tmp_path / "refl" / "episodes").glob("*.json"))


def _decoded(payload) -> bytes:
    from services.common.images import decode_image

    return decode_image(payload).tobytes()


def test_a_rerun_skips_written_states_and_hard_examples_drop_right_first_actions(source, sim, tmp_path):
    out = tmp_path / "refl"
    request = ReflectionRequest(source=source, out_dir=out, states=4, candidates=1, horizon=1)
    expert_policy = ScriptedPolicy(lambda req: "done")  # then every legal action in order
    collect_reflections(request, sim, expert_policy, progress=False)
    calls = len(expert_policy.proposals)
    again = collect_reflections(request, sim, expert_policy, progress=False)
    assert len(expert_policy.proposals) == calls and again["run"]["states_new"] == 0
    assert again["examples"] == 4

    hard = ReflectionRequest(source=source, out_dir=tmp_path / "hard", states=4, candidates=1, horizon=1,
                             keep_right=0.0)
    manifest = collect_reflections(hard, sim, ScriptedPolicy(first_color_picker), progress=False)
    assert manifest["first_right"] == 0  # every state whose best first action was right is left out
    assert manifest["run"]["states_new"] == 4


def test_request_errors_say_what_was_expected(tmp_path):
    with pytest.raises(ValueError, match="collected dataset directory with episodes/ or an evaluation run directory"):
        ReflectionRequest(source=tmp_path, out_dir=tmp_path / "o", states=1)
    with pytest.raises(ValueError, match="--keep-right must be in"):
        ReflectionRequest(source=tmp_path, out_dir=tmp_path / "o", states=1, keep_right=2)


def test_an_evaluation_run_is_a_source_its_replayed_states_labelled_by_the_expert(sim, tmp_path):
    """The closed loop's own states: an evaluation's results.jsonl has no expert labels,
    the replay asks the expert at each chosen state."""
    run = tmp_path / "eval"
    assert main(["eval", "--mode", "random", "--tasks", "seeds:3-3", "--max-steps", "6", "--concurrency", "1",
                 "--in-process", "--filmstrips", "0", "--quiet", "--out", str(run)]) == 0
    record = json.loads((run / "results.jsonl").read_text().splitlines()[0])
    request = ReflectionRequest(source=run, out_dir=tmp_path / "refl", states=4, candidates=2, horizon=2)
    manifest = collect_reflections(request, sim, ScriptedPolicy(first_color_picker), progress=False)
    rows = json.loads((tmp_path / "refl" / LLAVA_FILE).read_text())
    assert manifest["states"] == 4 and len(rows) == 8
    task = TaskSpec(**record["task"])
    actions = [step["action"] for step in record["steps"]]
    for row in rows:
        state = sim.reset(task, record["init_seed"]).state
        for action in actions[: row["t"]]:
            state = sim.step(task, state, action).state
        expert = sim.expert(task, state)
        assert row["conversations"][1]["value"] == expert.action and row["acceptable"] == expert.acceptable
    assert len(load_examples([tmp_path / "refl"])) == 8  # no perception labels: the trainer reads it all the same

    both = tmp_path / "both"
    both.mkdir()
    lines = (run / "results.jsonl").read_text().splitlines()
    other = json.loads(lines[0]) | {"mode": "propose"}
    (both / "results.jsonl").write_text("\n".join([lines[0], json.dumps(other)]) + "\n")
    with pytest.raises(ValueError, match="several modes"):
        collect_reflections(ReflectionRequest(source=both, out_dir=tmp_path / "o", states=1), sim,
                            ScriptedPolicy(first_color_picker), progress=False)


def test_with_propose_every_chosen_state_also_gives_the_experts_action_as_a_propose_example(source, sim, tmp_path):
    """DAgger at the chosen states: a propose example at each, the reflection kept or not."""
    from services.vlm_server.prompts import HISTORY_LENGTH, propose_prompt

    out = tmp_path / "refl"
    request = ReflectionRequest(source=source, out_dir=out, states=4, candidates=1, horizon=1, keep_right=0.0,
                                propose=True)
    policy = ScriptedPolicy(lambda req: "done")  # right or wrong, each state still gets its propose example
    manifest = collect_reflections(request, sim, policy, progress=False)
    rows = json.loads((out / LLAVA_FILE).read_text())
    proposed = [r for r in rows if r["kind"] == "propose"]
    assert manifest["propose_examples"] == len(proposed) == 4
    assert manifest["examples"] == len(rows) - 4 == sum(not r["first_right"] for r in proposed)
    episodes = {(e["task"]["seed"], e["init_seed"]): e
                for e in (json.loads(p.read_text()) for p in (source / "episodes").glob("*.json"))}
    from PIL import Image
    for row in proposed:
        episode = episodes[(row["task"], row["init_seed"])]
        step = episode["steps"][row["t"]]
        history = [s["action"] for s in episode["steps"]][max(0, row["t"] - HISTORY_LENGTH):row["t"]]
        assert row["conversations"] == [{"from": "human", "value": propose_prompt(history, episode["colors"])},
                                        {"from": "gpt", "value": step["expert_action"]}]
        assert len(row["image"]) == 2
        recorded = source / "frames" / f"{row['task']}_{row['init_seed']}" / f"{row['t']:03d}.png"
        assert Image.open(out / row["image"][1]).tobytes() == Image.open(recorded).tobytes()
    examples = load_examples([out])
    assert sorted(e.kind for e in examples) == sorted(r["kind"] for r in rows)
