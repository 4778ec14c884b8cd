"""Perception supervision: labels from the recorded piece facts and the generator's
dependency edges, the read-out loss on slot tokens, and linear probes."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.common.actions import COLORS
from services.common.training_log import read_metrics
from services.sim_worker.assembly.generator import generate_board
from services.vlm_server.perception import FACTS, PerceptionHeads, goal_tops, must_precede, state_labels


def test_must_precede_is_the_closure_of_the_dependency_edges():
    board = next(b for b in (generate_board(s) for s in range(50)) if len(b.edges) >= 2)
    colors = [p.color for p in board.pieces]
    precedes = must_precede(board.seed)
    for p, q in board.edges:
        assert precedes[(colors[p], colors[q])] and not precedes[(colors[q], colors[p])]
    for (a, b), before in precedes.items():  # transitive
        if before:
            assert all(precedes[(a, c)] for (x, c), later in precedes.items() if x == b and later)


def test_goal_tops_order_every_related_pair_as_must_precede():
    for seed in range(40):
        precedes, tops = must_precede(seed), goal_tops(seed)
        for (a, b), before in precedes.items():
            if before or precedes[(b, a)]:
                assert (tops[a] < tops[b]) == before, (seed, a, b)


def write_episode(root: Path, task: int, facts: list[dict]) -> list[str]:
    board = generate_board(task)
    colors = [p.color for p in board.pieces]
    (root / "episodes").mkdir(parents=True, exist_ok=True)
    steps = [{"t": t, "action": "done", "piece_facts": {c: f for c in colors}} for t, f in enumerate(facts)]
    (root / "episodes" / f"{task}_0.json").write_text(json.dumps(
        {"task": {"seed": task}, "init_seed": 0, "colors": colors, "steps": steps}))
    return colors


def test_state_labels_read_the_step_and_refuse_nothing_silently(tmp_path):
    fact = {"at_goal": True, "held": False, "upright": True, "misplaced": False}
    colors = write_episode(tmp_path, 7, [fact])
    label = state_labels(tmp_path, 7, 0, 0)
    assert label.colors == colors and label.facts[colors[0]]["at_goal"]
    assert state_labels(tmp_path, 7, 0, 5) is None  # no such step
    assert state_labels(tmp_path, 8, 0, 0) is None  # no such episode


def test_the_read_out_loss_trains_the_slots_it_reads(tmp_path):
    fact = {"at_goal": False, "held": True, "upright": False, "misplaced": False}
    write_episode(tmp_path, 7, [fact])
    labels = [state_labels(tmp_path, 7, 0, 0)]
    heads = PerceptionHeads(8)
    goal = torch.zeros(1, 16, 8, requires_grad=True)
    current = torch.zeros(1, 16, 8, requires_grad=True)
    loss = heads.loss(goal, current, labels)
    loss.backward()
    used = {COLORS.index(c) for c in labels[0].colors}
    touched = {k for k in range(16) if current.grad[0, k].abs().sum() > 0}
    assert touched == used and torch.isfinite(loss)
    assert {k for k in range(16) if goal.grad[0, k].abs().sum() > 0} == used  # must-precede and tops
    assert labels[0].tops == goal_tops(7) and set(labels[0].tops) == set(labels[0].colors)
    assert heads.loss(goal, current, [None]) is None
    assert len(FACTS) == heads.facts.out_features


def test_the_colour_list_read_out_reads_each_colour_word_and_learns_its_top():
    from services.vlm_server.perception import HEIGHT_SCALE, ColorListReadout, StateLabels

    colors = ["red", "blue"]
    facts = {c: {"at_goal": c == "red", "held": False, "upright": True} for c in colors}
    label = StateLabels(colors, facts, {("red", "blue"): True, ("blue", "red"): False},
                        {"red": "DONE", "blue": "READY"}, {"red": 2, "blue": 6})
    torch.manual_seed(0)
    readout = ColorListReadout(8)
    hidden = torch.randn(1, 10, 8, requires_grad=True)
    positions = [{"red": 3, "blue": 5}]
    loss = readout.loss(hidden, positions, [label])
    loss.backward()
    assert {t for t in range(10) if hidden.grad[0, t].abs().sum() > 0} == {3, 5}  # only the colour words
    assert readout.loss(hidden, positions, [None]) is None
    optimizer = torch.optim.Adam(readout.parameters(), lr=0.05)
    for _ in range(200):
        optimizer.zero_grad()
        readout.loss(hidden.detach(), positions, [label]).backward()
        optimizer.step()
    tops = readout.out(hidden[0, [3, 5]].detach())[:, -1] * HEIGHT_SCALE  # voxels
    assert tops.tolist() == pytest.approx([2, 6], abs=0.3)


def test_perception_weight_needs_the_colour_slot_tower(tmp_path):
    from services.vlm_server.train import TrainConfig, _perception, build_model

    config = TrainConfig(data=[], out=str(tmp_path), perception_weight=1.0,
                         spec=dict(vision="clip", image_size=32, vision_hidden=32, vision_layers=1, text_hidden=32,
                                   text_layers=1, text_heads=2))
    model, _ = build_model(config)
    with pytest.raises(ValueError, match="colour-slot vision tower"):
        _perception(config, model)


def test_tower_pretraining_trains_the_tower_and_writes_a_checkpoint(tmp_path):
    from orchestrator.cli import main
    from services.vlm_server.model import VLMPolicy
    from services.vlm_server.perception import TowerPretraining, pretrain_checkpoint

    data = tmp_path / "data"
    assert main(["collect", "--tasks", "seeds:3-4", "--inits", "1", "--image-size", "64", "--workers", "1",
                 "--quiet", "--out", str(data)]) == 0
    torch.set_num_threads(1)
    spec = dict(vision="color-slots", image_size=32, vision_hidden=16, vision_layers=1, text_hidden=16,
                text_layers=1, text_heads=2)
    settings = TowerPretraining(data=[str(data)], held_out=str(data), steps=4, batch_size=4, held_out_from=4)
    record = pretrain_checkpoint(settings, tmp_path / "out", spec=spec, progress=False)
    held_out_states = sum(1 for r in json.loads((data / "llava.json").read_text())
                          if r["kind"] == "propose" and r["task"] == 4)
    n_colors = len(generate_board(4).pieces)
    assert record["at_goal"]["cases"] == held_out_states * n_colors
    assert record["precedes"]["cases"] == held_out_states * n_colors * (n_colors - 1)
    assert 0 <= record["upright_off_goal"]["accuracy"] <= 1 and record["steps"] == 4
    assert 0 < record["height_order"]["cases"] <= record["precedes"]["cases"]
    rows = read_metrics(tmp_path / "out" / "metrics.jsonl")  # every step's loss and learning rate, then held out
    steps = [r for r in rows if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2, 3, 4] and steps[0]["lr"] == pytest.approx(2e-3 / 50)  # warm-up
    assert np.mean([r["loss"] for r in steps]) == pytest.approx(record["final_loss"])
    (held,) = [r for r in rows if "eval" in r]
    assert held["step"] == 4 and held["eval"]["at_goal"]["accuracy"] == record["at_goal"]["accuracy"]
    saved = json.loads((tmp_path / "out" / "vision_record.json").read_text())
    assert saved["settings"]["spec"] == spec and "git_commit" in saved
    # the saved tower is the trained one: a fresh build of the same spec differs from it
    trained = VLMPolicy.load(tmp_path / "out").model.model.vision_tower.state_dict()
    fresh = pretrain_checkpoint(TowerPretraining(data=[str(data)], held_out=str(data), steps=0, batch_size=4,
                                                 held_out_from=4), tmp_path / "fresh", spec=spec, progress=False)
    assert fresh["steps"] == 0
    untrained = VLMPolicy.load(tmp_path / "fresh").model.model.vision_tower.state_dict()
    assert any(not torch.allclose(trained[k].float(), untrained[k].float()) for k in trained)
    with pytest.raises(ValueError, match="no labelled states"):
        pretrain_checkpoint(TowerPretraining(data=[str(data)], held_out=str(data), steps=1, held_out_from=0),
                            tmp_path / "none", spec=spec, progress=False)
    # collected states carry their labels: held-out pick-ups are broken down by regime
    from services.vlm_server.train import evaluate_accuracy, load_examples

    examples = [e for e in load_examples([data]) if e.kind == "propose"]
    metrics = evaluate_accuracy(VLMPolicy.load(tmp_path / "out"), examples, progress=False)
    regimes = metrics["pick_up_by_regime"]
    assert set(regimes) <= {"build", "remove"} and regimes
    assert sum(r["states"] for r in regimes.values()) == metrics["by_verb"]["pick up"]["states"]
    for r in regimes.values():
        assert r["accuracy"] == pytest.approx(1 - sum(r["wrong_picks"].values()) / r["states"])
    with pytest.raises(ValueError, match="growing a tower needs --init"):
        pretrain_checkpoint(settings, tmp_path / "grown", spec=spec, progress=False, grow=True)
    with pytest.raises(ValueError, match="grows only by features it lacks"):  # a colour-slot tower has no board window
        pretrain_checkpoint(settings, tmp_path / "grown", init=str(tmp_path / "out"), progress=False, grow=True,
                            spec={**spec, "vision": "board-pairs", "image_size": 112})
