"""The history-only baseline: colours abstracted to their rank in the prompt's list,
the longest seen history suffix wins, scored against the acceptable set."""

from __future__ import annotations

import json
from pathlib import Path

from services.vlm_server import prompts
from services.vlm_server.baselines import HistoryOnlyPolicy, history_baseline_accuracy


def rows(task: int, colors: list[str]) -> list[dict]:
    """After `pick up X` the expert inserts X; with nothing done it picks the first colour."""
    out = []
    for t, (history, answer) in enumerate([([], f"pick up {colors[0]}"),
                                           ([f"pick up {colors[0]}"], f"insert {colors[0]}"),
                                           ([f"pick up {colors[0]}", f"insert {colors[0]}"],
                                            f"pick up {colors[1]}")]):
        out.append({"id": f"{task}_{t}", "image": [], "kind": "propose", "task": task, "init_seed": 0, "t": t,
                    "acceptable": [answer],
                    "conversations": [{"from": "human", "value": prompts.propose_prompt(history, colors)},
                                      {"from": "gpt", "value": answer}]})
    return out


def test_history_only_policy_transfers_across_colours_by_rank():
    policy = HistoryOnlyPolicy().fit(
        (r["conversations"][0]["value"], r["conversations"][1]["value"]) for r in rows(1, ["blue", "red"]))
    assert policy.predict(prompts.propose_prompt(["pick up green"], ["green", "yellow"])) == "insert green"
    assert policy.predict(prompts.propose_prompt([], ["green", "yellow"])) == "pick up green"
    # an unseen history backs off to a shorter suffix
    unseen = ["put down yellow", "pick up green"]
    assert policy.predict(prompts.propose_prompt(unseen, ["green", "yellow"])) == "insert green"


def test_accuracy_is_scored_on_held_out_boards_only(tmp_path: Path):
    train, held = tmp_path / "train", tmp_path / "held"
    train.mkdir()
    held.mkdir()
    (train / "llava.json").write_text(json.dumps(rows(1, ["blue", "red"]) + rows(950, ["pink", "gray"])))
    (held / "llava.json").write_text(json.dumps(rows(950, ["green", "yellow"]) + rows(2, ["blue", "red"])))
    report = history_baseline_accuracy([train], held, held_out_from=900)
    assert report["states"] == 3 and report["accuracy"] == 1.0
    assert report["by_verb"]["pick up"]["states"] == 2
