"""The tower's height reader: trained on rendered goals, scored by the order its tops
give the goal's related pairs, resumable by epoch."""

from __future__ import annotations

import pytest
import torch

from services.common.training_log import TrainingLog, read_metrics
from services.sim_worker.goal_renders import render_goal_shards
from services.vlm_server.heights import HeightPretraining, goal_cases, pretrain_heights_checkpoint, train_height_reader
from services.vlm_server.model import TinyLlavaSpec, VLMPolicy, build_processor, build_tiny_model, build_tokenizer
from services.vlm_server.perception import goal_tops

SPEC = TinyLlavaSpec(vision="board-pairs", image_size=112, vision_hidden=32, vision_layers=1, text_hidden=32,
                     text_layers=1, text_heads=2)


@pytest.fixture(scope="module")
def goals(tmp_path_factory):
    root = tmp_path_factory.mktemp("goals")
    render_goal_shards(0, 9, root / "train", shard_size=5, progress=False)
    render_goal_shards(900, 902, root / "held_out", shard_size=5, progress=False)
    tok = build_tokenizer()
    VLMPolicy(build_tiny_model(SPEC, tok, seed=0), build_processor(tok, SPEC), "test").save(root / "pairs")
    return root


def test_the_reader_learns_from_goals_and_the_checkpoint_reads_tops(goals, tmp_path):
    settings = HeightPretraining([str(goals / "train")], [str(goals / "held_out")], epochs=4, batch_size=8, lr=3e-3)
    record = pretrain_heights_checkpoint(settings, tmp_path / "heights", str(goals / "pairs"), progress=False)
    history = record["history"]
    assert record["settings"]["grown"] and len(history) == 4 and record["train_goals"] == 10
    assert history[-1]["train_loss"] < history[0]["train_loss"]
    final = record["final"]
    assert 0 <= final["order_on_related_pairs"] <= 1 and final["related_pairs"] > 0
    assert final["cases"] + final["hidden_colours"] == sum(len(goal_tops(s)) for s in range(900, 903))
    assert (tmp_path / "heights" / "heights_record.json").exists()
    rows = read_metrics(tmp_path / "heights" / "metrics.jsonl")  # every step, each epoch's held-out order
    per_epoch = -(-record["train_cases"] // 8)
    assert [r["step"] for r in rows if "loss" in r] == list(range(1, 4 * per_epoch + 1))
    assert {r["lr"] for r in rows if "loss" in r} == {3e-3}
    held = [r for r in rows if "eval" in r]
    assert [(r["step"], r["epoch"]) for r in held] == [(per_epoch * e, e) for e in (1, 2, 3, 4)]
    assert [r["eval"]["order_on_related_pairs"] for r in held] == [h["order_on_related_pairs"] for h in history]
    policy = VLMPolicy.load(tmp_path / "heights")
    tower = policy.model.model.vision_tower
    assert tower.config.height_channels > 0
    # the loaded reader is the trained one: the same held-out tops, to fp16's rounding
    scored = goal_cases(tower, policy.processor, [str(goals / "held_out")], 900, True)
    with torch.no_grad():
        tops = tower.height_reader(scored.inputs(torch.arange(len(scored.tops))))
    assert (tops - scored.tops).abs().mean().item() == pytest.approx(final["top_error_voxels"], abs=0.05)


def test_a_finished_epoch_is_not_trained_again(goals, tmp_path):
    from services.vlm_server.model import grow_vision_tower

    policy = VLMPolicy.load(goals / "pairs")
    model, processor = grow_vision_tower(policy.model, policy.processor,
                                         TinyLlavaSpec(**{**SPEC.__dict__, "vision": "board-heights"}))
    tower = model.model.vision_tower
    settings = HeightPretraining([str(goals / "train")], [str(goals / "held_out")], epochs=1, batch_size=8)
    first = train_height_reader(tower, processor, settings, tmp_path / "resume", progress=False)
    weights = {k: v.clone() for k, v in tower.height_reader.state_dict().items()}
    again = train_height_reader(tower, processor, settings, tmp_path / "resume", progress=False)
    assert again["history"] == first["history"]
    assert all(torch.equal(weights[k], v) for k, v in tower.height_reader.state_dict().items())
    more = HeightPretraining(**{**settings.__dict__, "epochs": 2})  # asked for more, it goes on from the last
    longer = train_height_reader(tower, processor, more, tmp_path / "resume", progress=False)
    assert longer["history"][:1] == first["history"] and [r["epoch"] for r in longer["history"]] == [1, 2]
    assert any(not torch.equal(weights[k], v) for k, v in tower.height_reader.state_dict().items())
    with pytest.raises(ValueError, match="another training configuration"):  # another lr: not the same run
        train_height_reader(tower, processor, HeightPretraining(**{**more.__dict__, "lr": 1e-4}),
                            tmp_path / "resume", progress=False)


def test_held_out_boards_never_train_and_a_tower_without_a_reader_is_refused(goals):
    policy = VLMPolicy.load(goals / "pairs")
    tower = policy.model.model.vision_tower
    with pytest.raises(ValueError, match="board 900, which is not a training board"):
        goal_cases(tower, policy.processor, [str(goals / "held_out")], 900, False)
    with pytest.raises(ValueError, match="board 0, which is not a held-out board"):
        goal_cases(tower, policy.processor, [str(goals / "train")], 900, True)
    settings = HeightPretraining([str(goals / "train")], [str(goals / "held_out")], epochs=1)
    with pytest.raises(ValueError, match="no height reader"):
        train_height_reader(tower, policy.processor, settings, progress=False)



def test_a_stop_mid_epoch_writes_a_point_there_and_the_resumed_run_ends_as_one_never_stopped(tmp_path):
    """The readers' loop (heights, relations, upright): a stop (the CLI's Ctrl-C) after
    any step writes a point with the batches done of the epoch; the rerun skips exactly
    those batches and their mirror flips, to the weights and losses of a run never stopped."""
    from services.common.resume import TrainingStopped
    from services.vlm_server.heights import train_reader_epochs
    from tests.helpers import StopAfter

    cases = torch.Generator().manual_seed(0)
    x, y = torch.randn(50, 4, generator=cases), torch.randn(50, 1, generator=cases)
    settings = HeightPretraining(["unused"], ["unused"], epochs=3, batch_size=8)  # 7 batches an epoch

    def run(out, stop=None):
        torch.manual_seed(0)
        reader = torch.nn.Linear(4, 1)
        history, _ = train_reader_epochs(
            reader, settings, 50, out / "resume", False, "test",
            lambda rows, flip: torch.nn.functional.mse_loss(reader(-x[rows] if flip else x[rows]), y[rows]),
            lambda: {"held_out": round(torch.nn.functional.mse_loss(reader(x), y).item(), 6)}, stop,
            TrainingLog(out, "test"))
        return reader.state_dict(), [{k: v for k, v in r.items() if k != "elapsed_s"} for r in history]

    expected, expected_history = run(tmp_path / "straight")
    with pytest.raises(TrainingStopped) as stopped:  # one look before the loop, then one per step
        run(tmp_path / "stopped", StopAfter(1 + 7 + 3))
    assert (stopped.value.step, stopped.value.total) == (7 + 3, 21)
    weights, history = run(tmp_path / "stopped")
    assert history == expected_history and all(torch.equal(expected[k], v) for k, v in weights.items())
    # the curves of the stopped and resumed run: every step once, with the losses of the run never stopped
    straight, resumed = (read_metrics(tmp_path / name / "metrics.jsonl") for name in ("straight", "stopped"))
    assert [r["step"] for r in resumed if "loss" in r] == list(range(1, 22))
    assert [r["loss"] for r in resumed if "loss" in r] == pytest.approx([r["loss"] for r in straight if "loss" in r])
    assert [(r["step"], r["eval"]) for r in resumed if "eval" in r] == [
        (7 * h["epoch"], {"held_out": h["held_out"]}) for h in expected_history]
    assert [r["from_step"] for r in resumed if r.get("event") == "resume"] == [10]
