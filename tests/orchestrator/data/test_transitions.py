"""Transition collection for the dynamics model: sub-optimal (noised expert) policies
in real MuJoCo rollouts on 2 boards with 2 spawned workers, the frames and the
index, the held-out split by board, and resuming (finished episodes are skipped)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orchestrator.cli import main
from orchestrator.data.episodes import EpisodeKey, NoisyExpertPolicy
from orchestrator.data.transitions import MANIFEST_FILE, TransitionRequest, parse_p, policy_seed
from services.common.actions import DONE, legal_actions
from services.common.schemas import ExpertResponse
from services.dynamics_server.data import INDEX_FILE, chains, load_transitions, read_frame

ARGS = ["collect-transitions", "--tasks", "seeds:3-4", "--inits", "1", "--p", "0.5,1", "--max-steps", "4",
        "--image-size", "48", "--held-out-from", "4", "--quiet"]


def collect(out: Path, workers: int = 2) -> dict:
    assert main([*ARGS, "--workers", str(workers), "--out", str(out)]) == 0
    return json.loads((out / MANIFEST_FILE).read_text())


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("transitions")
    return out, collect(out)


def test_noisy_expert_policy() -> None:
    expert = ExpertResponse(action="pick up red", acceptable=["pick up red"], task_status="READY",
                            piece_status={"red": "READY", "blue": "BLOCKED_P"})
    assert all(NoisyExpertPolicy(0.0, 1).act(expert) == "pick up red" for _ in range(20))
    noisy = NoisyExpertPolicy(1.0, "seed")
    drawn = [noisy.act(expert) for _ in range(200)]
    legal = set(legal_actions(["blue", "red"])) - {DONE}
    assert set(drawn) == legal  # uniform over the legal actions, never done
    again = NoisyExpertPolicy(1.0, "seed")
    assert [again.act(expert) for _ in range(200)] == drawn
    half = NoisyExpertPolicy(0.5, policy_seed(EpisodeKey(3, 0), 0.5))
    replaced = sum(half.act(expert) != "pick up red" for _ in range(2000))
    assert 800 < replaced < 1000  # p = 0.5, minus the 1/8 random draws that hit the expert's action
    assert parse_p("0.2, 0.5,1") == (0.2, 0.5, 1.0)
    for bad in ("", "1.5", "a", "0.5,0.5"):
        with pytest.raises(ValueError):
            parse_p(bad)
    with pytest.raises(ValueError, match="workers"):
        TransitionRequest(out_dir=Path("x"), workers=0)


def test_frames_index_and_split(collected) -> None:
    out, manifest = collected
    assert manifest["episodes"] == manifest["episodes_new"] == 4 and manifest["episodes_failed"] == 0
    transitions = load_transitions(out)
    assert len(transitions) == manifest["transitions"] == manifest["run"]["steps_new"]
    assert {(t.task, t.p) for t in transitions} == {(3, 0.5), (3, 1.0), (4, 0.5), (4, 1.0)}
    assert {t.split for t in transitions if t.task == 4} == {"held_out"}
    assert {t.split for t in transitions if t.task == 3} == {"train"}
    assert manifest["by_split"] == {"train": sum(t.task == 3 for t in transitions),
                                    "held_out": sum(t.task == 4 for t in transitions)}
    for tr in transitions:
        assert tr.image.startswith(f"p{tr.p:g}/frames/{tr.task}_0/")
        assert read_frame(tr.path("image")).shape == (48, 48, 3) and tr.path("next_image").exists()
        assert tr.random == (tr.action != tr.expert_action)
        assert not (tr.random and tr.action == DONE)
    assert any(t.random for t in transitions) and any(not t.executed for t in transitions)
    episode = json.loads((out / "p1" / "episodes" / "3_0.json").read_text())
    assert episode["policy"] == "noisy-expert(p=1)" and len(episode["steps"]) >= 1
    assert [t.t for t in transitions if t.episode == "p1/3_0"] == list(range(len(episode["steps"])))
    # consecutive transitions of one episode chain (frame t+1 of one is frame t of the next)
    for run in chains(transitions, 2):
        assert run[0].next_image == run[1].image
    lines = (out / INDEX_FILE).read_text().splitlines()
    assert set(json.loads(lines[0])) >= {"task", "init", "p", "t", "action", "executed", "image", "next_image"}
    assert manifest["command"].startswith("reflectvlm collect-transitions --tasks seeds:3-4 --inits 1 --p 0.5,1")


def test_rerun_skips_finished_episodes_and_redoes_a_missing_one(collected) -> None:
    out, first = collected
    index = (out / INDEX_FILE).read_text()
    again = collect(out, workers=1)
    assert again["episodes_new"] == 0 and again["episodes_skipped"] == 4
    assert (out / INDEX_FILE).read_text() == index
    (out / "p0.5" / "episodes" / "4_0.json").unlink()  # as if that episode had been in flight in a crash
    redo = collect(out, workers=1)
    assert redo["episodes_new"] == 1 and redo["episodes_skipped"] == 3
    assert (out / INDEX_FILE).read_text() == index  # seeded: the same episode again
