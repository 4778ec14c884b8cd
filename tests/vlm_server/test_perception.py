"""Perception supervision: labels from the recorded piece facts and the generator's
dependency edges, the read-out loss on slot tokens, and linear probes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from services.common.actions import COLORS
from services.sim_worker.assembly.generator import generate_board
from services.vlm_server.perception import FACTS, PerceptionHeads, must_precede, state_labels


def test_must_precede_is_the_closure_of_the_dependency_edges():
    board = next(b for b in (generate_board(s) for s in range(50)) if len(b.edges) >= 2)
    colors = [p.color for p in board.pieces]
    precedes = must_precede(board.seed)
    for p, q in board.edges:
        assert precedes[(colors[p], colors[q])] and not precedes[(colors[q], colors[p])]
    for (a, b), before in precedes.items():  # transitive
        if before:
            assert all(precedes[(a, c)] for (x, c), later in precedes.items() if x == b and later)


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
    assert heads.loss(goal, current, [None]) is None
    assert len(FACTS) == heads.facts.out_features


def test_perception_weight_needs_the_colour_slot_tower(tmp_path):
    from services.vlm_server.train import TrainConfig, _perception, build_model

    config = TrainConfig(data=[], out=str(tmp_path), perception_weight=1.0,
                         spec=dict(vision="clip", image_size=32, vision_hidden=32, vision_layers=1, text_hidden=32,
                                   text_layers=1, text_heads=2))
    model, _ = build_model(config)
    with pytest.raises(ValueError, match="colour-slot vision tower"):
        _perception(config, model)
