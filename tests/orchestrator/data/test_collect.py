"""Expert data collection: real MuJoCo rollouts in spawned workers, the episode files,
the LLaVA relabeling (paper Fig. 2), resume after a crash, and the pure dataset builder."""

from __future__ import annotations

import base64
import json
from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.data.collect import MANIFEST_FILE, CollectRequest
from orchestrator.data.relabel import LLAVA_FILE, EpisodeFormatError, build_llava_dataset
from services.common.images import PNG_SIGNATURE
from services.common.schemas import TaskSpec
from services.sim_worker.simulator import Simulator
from services.vlm_server.prompts import format_colors, format_plan

HORIZON = 3  # shorter than the episodes of task 4 (5 steps), so plans are both full and truncated
ARGS = ["collect", "--tasks", "seeds:3-4", "--inits", "1", "--horizon", str(HORIZON), "--image-size", "64",
        "--quiet"]
NAMES = ["3_0", "4_0"]


def collect(out: Path, workers: int = 2, *extra: str) -> dict:
    assert main([*ARGS, "--workers", str(workers), "--out", str(out), *extra]) == 0
    return json.loads((out / MANIFEST_FILE).read_text())


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("collect")
    return out, collect(out)


def episode(out: Path, name: str) -> dict:
    return json.loads((out / "episodes" / f"{name}.json").read_text())


def test_episodes_frames_and_manifest(collected):
    out, manifest = collected
    assert manifest["episodes"] == manifest["episodes_new"] == 2 and manifest["episodes_failed"] == 0
    total = 0
    for name in NAMES:
        ep = episode(out, name)
        assert ep["success"] and ep["num_steps"] == len(ep["steps"]) >= 1
        assert ep["task"]["seed"] == int(name.split("_")[0]) and ep["init_seed"] == 0 and ep["colors"]
        assert set(ep["timings"]) == {"sim_s", "expert_s", "wall_s"}
        for t, step in enumerate(ep["steps"]):
            assert step["t"] == t and step["executed"] and step["action"] in step["acceptable"]
        frames = sorted(p.name for p in (out / "frames" / name).iterdir())
        assert len(frames) == ep["num_steps"] + 2
        assert frames == [f"{t:03d}.png" for t in range(ep["num_steps"] + 1)] + ["goal.png"]
        total += ep["num_steps"]
    assert manifest["steps"] == manifest["run"]["steps_new"] == total
    assert manifest["examples"] == {"propose": total, "reflect": total, "total": 2 * total}
    assert manifest["run"]["steps_per_s"] > 0 and manifest["horizon"] == HORIZON
    assert manifest["command"].startswith("reflectvlm collect --tasks seeds:3-4 --inits 1 --workers 2")


def test_frames_are_the_observations_the_policy_saw(collected):
    """Frame 0 is the reset image, frame t+1 the image after action t, as the simulator sent them."""
    out, _ = collected
    ep = episode(out, "4_0")
    sim = Simulator()
    try:
        task = TaskSpec(seed=4)
        reset = sim.reset(task, 0, (64, 64))
        frames = out / "frames" / "4_0"
        assert (frames / "goal.png").read_bytes() == base64.b64decode(reset.goal_image.data)
        assert (frames / "000.png").read_bytes() == base64.b64decode(reset.image.data)
        state = reset.state
        for t, step in enumerate(ep["steps"][:2]):
            assert sim.expert(task, state).action == step["action"]
            result = sim.step(task, state, step["action"], (64, 64))
            assert (frames / f"{t + 1:03d}.png").read_bytes() == base64.b64decode(result.image.data)
            state = result.state
    finally:
        sim.close()


def test_llava_dataset(collected):
    out, _ = collected
    examples = json.loads((out / LLAVA_FILE).read_text())
    steps = {name: episode(out, name)["steps"] for name in NAMES}
    assert len(examples) == 2 * sum(len(s) for s in steps.values())
    for ex in examples:
        assert [c["from"] for c in ex["conversations"]] == ["human", "gpt"]
        for path in ex["image"]:
            assert (out / path).read_bytes().startswith(PNG_SIGNATURE)
        assert ex["conversations"][1]["value"] in ex["acceptable"]
    by_id = {ex["id"]: ex for ex in examples}
    colors = episode(out, "4_0")["colors"]
    actions = [s["action"] for s in steps["4_0"]]

    propose = by_id["4_0_t002_propose"]
    assert propose["kind"] == "propose" and len(propose["image"]) == 2
    assert propose["image"] == ["frames/4_0/goal.png", "frames/4_0/002.png"]
    prompt = propose["conversations"][0]["value"]
    assert f"most recently executed actions are: {actions[0]}, {actions[1]}." in prompt
    assert format_colors(colors) in prompt and prompt.count("<image>") == 2
    assert propose["conversations"][1]["value"] == actions[2]

    reflect = by_id["4_0_t001_reflect"]
    assert reflect["kind"] == "reflect" and len(reflect["image"]) == 3
    assert reflect["image"][2] == f"frames/4_0/{1 + HORIZON:03d}.png"
    prompt = reflect["conversations"][0]["value"]
    assert f"planned by the model is {format_plan(actions[1:1 + HORIZON])}, from which" in prompt
    assert prompt.count("<image>") == 3 and format_colors(colors) in prompt
    assert reflect["conversations"][1]["value"] == actions[1]

    last = by_id[f"4_0_t{len(actions) - 1:03d}_reflect"]  # truncated plan, future = the final frame
    assert last["image"][2] == f"frames/4_0/{len(actions):03d}.png"
    assert f"planned by the model is {actions[-1]}, from which" in last["conversations"][0]["value"]


def test_rerun_skips_everything_and_keeps_the_dataset(collected):
    out, _ = collected
    before = (out / LLAVA_FILE).read_bytes()
    manifest = collect(out)
    assert manifest["episodes_new"] == 0 and manifest["episodes_skipped"] == 2 and manifest["episodes"] == 2
    assert manifest["run"]["steps_new"] == 0
    assert (out / LLAVA_FILE).read_bytes() == before


def test_an_episode_without_its_json_is_redone(collected):
    out, _ = collected
    before = (out / LLAVA_FILE).read_bytes()
    record = out / "episodes" / "4_0.json"
    original = json.loads(record.read_text())
    record.unlink()  # a crash mid-episode: frames (some stale) but no JSON
    (out / "frames" / "4_0" / "999.png").write_bytes(b"stale")
    manifest = collect(out, 1)
    assert manifest["episodes_new"] == 1 and manifest["episodes_skipped"] == 1
    assert json.loads(record.read_text())["steps"] == original["steps"]
    assert not (out / "frames" / "4_0" / "999.png").exists()
    assert (out / LLAVA_FILE).read_bytes() == before


def test_collect_through_a_sim_worker_over_http(collected, live_server, tmp_path):
    from services.sim_worker.app import create_sim_app

    url = live_server(create_sim_app())
    out = tmp_path / "http"
    manifest = collect(out, 1, "--sim-url", url, "--limit", "1")  # task 3 only
    assert manifest["episodes"] == 1 and manifest["run"]["simulator"] == [url]
    assert f"--sim-url {url}" in manifest["command"]
    local, _ = collected
    assert episode(out, "3_0")["steps"] == episode(local, "3_0")["steps"]
    for frame in (local / "frames" / "3_0").iterdir():  # same PNG bytes as the in-process simulator
        assert (out / "frames" / "3_0" / frame.name).read_bytes() == frame.read_bytes()


def test_collect_sends_the_service_token_to_a_sim_worker_that_needs_one(live_server, tmp_path, monkeypatch):
    from services.common.settings import SimWorkerSettings
    from services.sim_worker.app import create_sim_app

    url = live_server(create_sim_app(SimWorkerSettings(port=0, auth_token="s3cret")))
    monkeypatch.setenv("REFLECTVLM_ORCH_SERVICE_RETRIES", "0")
    argv = [*ARGS, "--workers", "1", "--sim-url", url, "--limit", "1"]
    assert main([*argv, "--out", str(tmp_path / "without")]) == 1  # 401: the workers sent no token
    refused = json.loads((tmp_path / "without" / MANIFEST_FILE).read_text())
    assert refused["episodes_failed"] == 1 and refused["episodes"] == 0
    monkeypatch.setenv("REFLECTVLM_ORCH_SERVICE_AUTH_TOKEN", "s3cret")
    accepted = collect(tmp_path / "with", 1, "--sim-url", url, "--limit", "1")
    assert accepted["episodes"] == 1 and accepted["episodes_failed"] == 0
    transitions = ["collect-transitions", "--tasks", "seeds:3-3", "--p", "1.0", "--workers", "1", "--sim-url", url,
                   "--max-steps", "3", "--quiet", "--out", str(tmp_path / "transitions")]
    assert main(transitions) == 0
    assert json.loads((tmp_path / "transitions" / "manifest.json").read_text())["episodes_new"] == 1


# ------------------------------------------------------------------ pure builder


def write_episode(out: Path, seed: int, actions: list[str], colors=("red", "blue")) -> None:
    name = f"{seed}_0"
    frames = out / "frames" / name
    frames.mkdir(parents=True)
    for file in ["goal.png"] + [f"{t:03d}.png" for t in range(len(actions) + 1)]:
        (frames / file).write_bytes(PNG_SIGNATURE)
    steps = [{"t": t, "action": a, "acceptable": [a], "executed": True, "reason": None}
             for t, a in enumerate(actions)]
    (out / "episodes").mkdir(exist_ok=True)
    (out / "episodes" / f"{name}.json").write_text(json.dumps(
        {"task": {"seed": seed}, "init_seed": 0, "colors": list(colors), "steps": steps, "success": True}))


def test_build_llava_dataset_future_frames_at_the_episode_end(tmp_path):
    actions = ["pick up red", "insert red", "pick up blue", "reorient blue", "insert blue"]
    write_episode(tmp_path, 10, actions)
    write_episode(tmp_path, 2, actions[:2])
    examples = build_llava_dataset(tmp_path, horizon=2)
    assert [ex["task"] for ex in examples] == [2] * 4 + [10] * 10  # sorted by seed, not by file name
    reflect = {(ex["task"], ex["t"]): ex for ex in examples if ex["kind"] == "reflect"}
    futures = {t: reflect[(10, t)]["image"][2] for t in range(5)}
    assert futures == {0: "frames/10_0/002.png", 1: "frames/10_0/003.png", 2: "frames/10_0/004.png",
                       3: "frames/10_0/005.png", 4: "frames/10_0/005.png"}
    assert "planned by the model is insert blue, from which" in reflect[(10, 4)]["conversations"][0]["value"]
    assert "The next two steps planned by the model is reorient blue, insert blue" in \
        reflect[(10, 3)]["conversations"][0]["value"]
    assert reflect[(2, 0)]["image"][2] == reflect[(2, 1)]["image"][2] == "frames/2_0/002.png"
    assert build_llava_dataset(tmp_path, horizon=2) == examples


def test_build_llava_dataset_says_what_is_missing(tmp_path):
    write_episode(tmp_path, 1, ["pick up red", "insert red"])
    (tmp_path / "frames" / "1_0" / "002.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"002\.png is missing; expected 4 frames"):
        build_llava_dataset(tmp_path)
    (tmp_path / "episodes" / "1_0.json").write_text('{"task": {"seed": 1}}')
    with pytest.raises(EpisodeFormatError, match="missing init_seed, colors, steps"):
        build_llava_dataset(tmp_path)


def test_request_errors_say_what_was_expected(tmp_path):
    with pytest.raises(ValueError, match="horizon must be >= 1, got 0"):
        CollectRequest(tmp_path, horizon=0)
    with pytest.raises(ValueError, match="unknown policy 'vlm'; registered: expert"):
        CollectRequest(tmp_path, policy="vlm")
    with pytest.raises(SystemExit, match="unknown task set 'bogus'"):
        main(["collect", "--tasks", "bogus", "--out", str(tmp_path)])


def test_steps_record_the_piece_facts_behind_the_statuses(collected):
    out, _ = collected
    ep = episode(out, NAMES[0])
    for step in ep["steps"]:
        facts = step["piece_facts"]
        assert set(facts) == set(ep["colors"])
        for color, status in step["piece_status"].items():
            assert set(facts[color]) == {"at_goal", "upright", "held", "misplaced"}
            if status == "DONE":
                assert facts[color]["at_goal"] and not facts[color]["held"]
            if status == "BAD_D":
                assert not facts[color]["upright"]


def test_noisy_expert_collection_labels_every_state_with_the_expert(tmp_path):
    manifest = collect(tmp_path, 1, "--policy", "noisy-expert", "--noise", "0.5")
    assert "--policy noisy-expert --noise 0.5" in manifest["command"]
    steps = [s for name in NAMES for s in episode(tmp_path, name)["steps"]]
    off_path = [s for s in steps if s["action"] != s["expert_action"]]
    assert off_path, "with noise 0.5 some executed actions must differ from the expert's"
    assert all(s["action"] != "done" for s in off_path)
    assert all(episode(tmp_path, name)["policy"] == "noisy-expert(p=0.5)" for name in NAMES)
    rows = json.loads((tmp_path / LLAVA_FILE).read_text())
    labels = {(r["task"], r["t"], r["kind"]): r["conversations"][1]["value"] for r in rows}
    for name in NAMES:
        for step in episode(tmp_path, name)["steps"]:
            task = int(name.split("_")[0])
            assert labels[(task, step["t"], "propose")] == step["expert_action"]
            assert labels[(task, step["t"], "reflect")] == step["expert_action"]
    again = tmp_path / "again"
    collect(again, 1, "--policy", "noisy-expert", "--noise", "0.5")
    assert [s["action"] for s in episode(again, NAMES[0])["steps"]] == \
        [s["action"] for s in episode(tmp_path, NAMES[0])["steps"]]


def test_hasty_expert_inserts_a_blocked_piece_and_the_expert_labels_the_way_out(tmp_path):
    out = tmp_path / "hasty"
    assert main(["collect", "--tasks", "seeds:4-4", "--inits", "2", "--image-size", "64", "--quiet", "--workers", "1",
                 "--policy", "hasty-expert", "--noise", "1.0", "--out", str(out)]) == 0
    manifest = json.loads((out / MANIFEST_FILE).read_text())
    assert "--policy hasty-expert --noise 1.0" in manifest["command"]
    removal_states = 0
    for name in ("4_0", "4_1"):
        ep = episode(out, name)
        assert ep["policy"] == "hasty-expert(p=1)"
        steps = ep["steps"]
        rushed = [t for t, s in enumerate(steps) if s["action"] != s["expert_action"]
                  and s["action"].startswith("pick up") and s["piece_status"][s["action"][8:]] == "BLOCKED_P"]
        assert rushed, "with p = 1 the first pick-up while a piece is blocked must take a blocked one"
        for t in rushed:  # picked up, stood up if it lay, then inserted
            color = steps[t]["action"][8:]
            if steps[t]["executed"] and t + 2 < len(steps):  # not cut by the step limit
                after = [s["action"] for s in steps[t + 1:t + 3]]
                assert after[0] == f"insert {color}" or after == [f"reorient {color}", f"insert {color}"]
        removal_states += sum(any(v == "BAD_B" for v in s["piece_status"].values()) for s in steps)
        for s in steps:  # the labels stay the expert's
            assert s["expert_action"] in s["acceptable"]
    assert removal_states, "a rushed insertion must leave a piece blocking its predecessor"
    rows = json.loads((out / LLAVA_FILE).read_text())
    assert rows and all(r["conversations"][1]["value"] in r["acceptable"] for r in rows)


def test_noise_outside_zero_to_one_is_refused(tmp_path):
    with pytest.raises(ValueError, match=r"noise must be in \[0, 1\], got 1.5"):
        CollectRequest(out_dir=tmp_path, policy="noisy-expert", noise=1.5)
