"""The board-concepts tower's pair reader: trained on rendered goals against the
generator's must-precede relation, read into the concepts of frames that show a goal,
resumable by epoch."""

from __future__ import annotations

import pytest
import torch

from services.common.actions import COLORS
from services.common.training_log import read_metrics
from services.sim_worker.goal_renders import load_goal_shards, render_goal_shards
from services.vlm_server.heights import goal_cases
from services.vlm_server.model import TinyLlavaSpec, VLMPolicy
from services.vlm_server.perception import must_precede
from services.vlm_server.relations import (
    RelationPretraining,
    pair_cases,
    pretrain_relations_checkpoint,
    relation_scores,
    train_pair_reader,
)
from services.vlm_server.vision import CONCEPT_FACTS, CONCEPTS, RELATIONS, consistent_relations
from tests.fixtures import TINY_CONCEPTS, save_tiny_vlm


@pytest.fixture(scope="module")
def goals(tmp_path_factory):
    root = tmp_path_factory.mktemp("goals")
    render_goal_shards(0, 7, root / "train", shard_size=4, progress=False)
    render_goal_shards(900, 901, root / "held_out", shard_size=4, progress=False)
    save_tiny_vlm(root / "concepts", "test", spec=TINY_CONCEPTS)
    return root


def test_pairs_carry_the_goals_must_precede_and_the_scores_count_by_class(goals):
    policy = VLMPolicy.load(goals / "concepts")
    cases = pair_cases(goal_cases(policy.model.model.vision_tower, policy.processor, [str(goals / "train")], 900,
                                  False))
    assert len(cases.pairs) == len(cases.precedes) > 0
    for (frame, a, b), label in zip(cases.pairs.tolist()[:40], cases.precedes.tolist()[:40], strict=True):
        assert a != b and label == float(must_precede(cases.goals.seeds[frame])[(COLORS[a], COLORS[b])])
    assert cases.inputs(torch.arange(3)).shape[:2] == (3, 5)
    perfect = relation_scores(cases.precedes * 20 - 10, cases)
    assert perfect["accuracy"] == 1 and perfect["colour_sets_exact"] == 1
    assert perfect["must_precede"]["cases"] + perfect["need_not"]["cases"] == perfect["pairs"]
    wrong = relation_scores(10 - cases.precedes * 20, cases)
    assert wrong["accuracy"] == 0 and wrong["colour_sets_exact"] == 0


def test_the_reader_trains_resumes_and_the_checkpoint_reads_relations_on_goal_frames(goals, tmp_path):
    settings = RelationPretraining([str(goals / "train")], [str(goals / "held_out")], epochs=1, batch_size=16,
                                   lr=3e-3)
    record = pretrain_relations_checkpoint(settings, tmp_path / "relations", str(goals / "concepts"), progress=False)
    assert record["train_goals"] == 8 and len(record["history"]) == 1
    assert 0 <= record["final"]["accuracy"] <= 1 and record["final"]["pairs"] > 0
    rows = read_metrics(tmp_path / "relations" / "metrics.jsonl")
    assert rows[0]["trainer"] == "relations" and [r["step"] for r in rows if "loss" in r] == list(
        range(1, -(-record["train_pairs"] // 16) + 1))
    assert [r["eval"]["accuracy"] for r in rows if "eval" in r] == [record["final"]["accuracy"]]
    policy = VLMPolicy.load(tmp_path / "relations")
    tower = policy.model.model.vision_tower.eval()
    again = train_pair_reader(tower, policy.processor, settings, tmp_path / "relations" / "resume", progress=False)
    assert again["history"] == record["history"]  # a finished epoch is not trained again
    with pytest.raises(ValueError, match="another training configuration"):
        train_pair_reader(tower, policy.processor, RelationPretraining(**{**settings.__dict__, "lr": 1e-4}),
                          tmp_path / "relations" / "resume", progress=False)

    # a frame read as showing the goal gets its relations from the pair reader, others none
    seed, _init, image = next(iter(load_goal_shards([str(goals / "held_out")])))
    pixels = policy.processor.image_processor([image], return_tensors="pt")["pixel_values"].float()
    first = CONCEPTS.index(RELATIONS[0])
    present = torch.zeros(1, len(COLORS), dtype=torch.bool)
    present[0, :3] = True
    facts = torch.zeros(1, len(COLORS), len(CONCEPT_FACTS))
    facts[0, :3, CONCEPT_FACTS.index("at_goal")] = 1.0
    with torch.no_grad():
        window, board = tower.board_masks(pixels)
        relations = tower.read_relations(window, board, present, present, facts)
        assert relations.shape == (1, len(COLORS), len(COLORS)) and relations[0, :3, :3].sum() > 0
        assert (relations[0, 3:] == 0).all() and (relations[0, :, 3:] == 0).all()
        assert (relations[0].diagonal() == 0).all()
        facts[0, 1, CONCEPT_FACTS.index("held")] = 1.0  # one piece held: not the goal
        assert (tower.read_relations(window, board, present, present, facts) == 0).all()
        read = tower.read_concepts(pixels)
    absent = read[0, :, CONCEPTS.index("present")] <= 0.5
    assert (read[0, absent, first:] == 0).all()


def test_a_tower_without_concepts_is_refused(goals, tmp_path):
    spec = TinyLlavaSpec(**{**TINY_CONCEPTS.__dict__, "vision": "board-heights"})
    save_tiny_vlm(tmp_path / "heights", "test", spec=spec)
    settings = RelationPretraining([str(goals / "train")], [str(goals / "held_out")], epochs=1)
    with pytest.raises(ValueError, match="without concepts"):
        pretrain_relations_checkpoint(settings, tmp_path / "out", str(tmp_path / "heights"), progress=False)


def test_consistent_relations_keep_the_likelier_of_a_pair_and_close_chains():
    before = torch.zeros(2, 4, 4)  # (a, b): a before b; the reader's tensor is its transpose
    before[0, 0, 1], before[0, 1, 0] = 0.9, 0.6  # a clash: 0 before 1 is the likelier
    before[0, 1, 2], before[0, 2, 3] = 0.7, 0.55  # a chain 0 -> 1 -> 2 -> 3
    before[0, 3, 2] = 0.3  # not a decision: left as it is
    out = consistent_relations(before.transpose(1, 2)).transpose(1, 2)
    assert out[0, 1, 0] < 0.5 and out[0, 0, 1] == pytest.approx(0.9)
    assert out[0, 0, 2] == pytest.approx(0.7) and out[0, 0, 3] == pytest.approx(0.55)
    assert out[0, 1, 3] == pytest.approx(0.55) and out[0, 3, 2] == pytest.approx(0.3)
    assert (out[0].diagonal() == 0).all() and (out[1] == 0).all()  # a frame with no reading stays empty
    cycle = torch.zeros(1, 3, 3)
    cycle[0, 0, 1], cycle[0, 1, 2], cycle[0, 2, 0] = 0.9, 0.8, 0.6  # the closure closes a cycle
    out = consistent_relations(cycle.transpose(1, 2)).transpose(1, 2)
    decided = out[0] > 0.5
    assert not (decided & decided.T).any()  # of a pair and its reverse, at most one
    assert decided[0, 1] and decided[1, 2] and decided[0, 2]  # the weakest link is what gives way
