"""The board-concepts tower: tokens made from a few concepts per colour (present, the
facts, the read top), teacher forcing with the true concepts, growing a board-heights
tower into it, fitting its concept head, and train-vlm on the true concepts."""

from __future__ import annotations

import json

import pytest
import torch

from services.common.actions import COLORS
from services.sim_worker.assembly.generator import generate_board
from services.vlm_server.model import (
    TinyLlavaSpec,
    VLMPolicy,
    build_processor,
    build_tiny_model,
    build_tokenizer,
    grow_vision_tower,
)
from services.vlm_server.vision import (
    CLASS_NAMES,
    CONCEPTS,
    NUM_CLASSES,
    ORACLE_READINGS,
    RELATIONS,
    ColorSlotVisionModel,
)

HEIGHTS = TinyLlavaSpec(vision="board-heights", image_size=112, vision_hidden=32, vision_layers=1, text_hidden=32,
                        text_layers=1, text_heads=2)
CONCEPT_SPEC = TinyLlavaSpec(**{**HEIGHTS.__dict__, "vision": "board-concepts"})


def _tower(spec: TinyLlavaSpec) -> ColorSlotVisionModel:
    return build_tiny_model(spec, build_tokenizer(), seed=1).model.vision_tower.eval()


def test_tokens_come_from_the_read_concepts_and_forcing_replaces_them():
    tower = _tower(CONCEPT_SPEC)
    pixels = torch.rand(2, 3, 112, 112, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        read = tower.read_concepts(pixels)
        assert read.shape == (2, NUM_CLASSES, len(CONCEPTS))
        assert read.min() >= 0 and read.max() <= 1
        assert (read[:, len(CLASS_NAMES) - 3:] == 0).all()  # the surfaces carry no concepts
        tokens = tower(pixels).last_hidden_state
        assert torch.allclose(tokens, tower.concept_tokens(read), atol=1e-5)
        absent = read[..., CONCEPTS.index("present")] <= 0.5
        assert (read[absent] == 0).all()  # a colour read as absent is a row of zeros
        # as the true concepts: a top only in place, top_read only in the board
        at_goal, misplaced = (read[..., CONCEPTS.index(f)] > 0.5 for f in ("at_goal", "misplaced"))
        assert (read[..., CONCEPTS.index("top")][~at_goal] == 0).all()
        assert (read[..., CONCEPTS.index("top_read")][~(at_goal | misplaced)] == 0).all()
        tower.config.presence_threshold = 0.999
        strict = tower.read_concepts(pixels)[..., : len(COLORS), 0]
        assert ((strict == 0) | (strict > 0.999)).all()  # a row is kept above the threshold only
        assert (strict == 0).sum() >= absent[:, : len(COLORS)].sum()
        tower.config.presence_threshold = 0.5
        true = torch.zeros_like(read)
        true[:, 0, :3] = 1.0  # red: present, in the board, held (whatever the pixels show)
        true[:, 1, 1:3] = 1.0  # orange not present: its facts do not count
        with tower.forcing(true):
            forced = tower(torch.zeros_like(pixels)).last_hidden_state  # the pixels are not read
        only_red = true.clone()
        only_red[:, 1] = 0.0
        assert torch.allclose(forced, tower.concept_tokens(only_red), atol=1e-5)
        assert (forced - tokens).abs().max() > 1e-3
        assert torch.allclose(tower(pixels).last_hidden_state, tokens, atol=1e-5)  # forcing ends with the block
    with pytest.raises(ValueError, match=r"concepts must be \[images, "):
        with tower.forcing(torch.zeros(2, NUM_CLASSES)):
            pass
    with pytest.raises(ValueError, match="forced concepts for 1 images, the batch has 2"):
        with torch.no_grad(), tower.forcing(true[:1]):
            tower(pixels)
    with pytest.raises(ValueError, match="needs a board-concepts tower"):
        with _tower(HEIGHTS).forcing(true):
            pass


def test_a_board_heights_tower_grows_into_concepts_keeping_what_it_reads():
    tok = build_tokenizer()
    model, processor = build_tiny_model(HEIGHTS, tok, seed=1), build_processor(tok, HEIGHTS)
    old = model.model.vision_tower.eval()
    pixels = torch.rand(2, 3, 112, 112, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        before = old._tokens(pixels)
    model, processor = grow_vision_tower(model, processor, CONCEPT_SPEC)
    tower = model.model.vision_tower.eval()
    assert tower.config.concept_hidden == 32 and hasattr(tower, "concept_head")
    with torch.no_grad():
        assert torch.allclose(tower._slot_tokens(pixels), before, atol=1e-5)  # the trunk is the old tower
    with pytest.raises(ValueError, match="grows only by features it lacks"):
        grow_vision_tower(model, processor, CONCEPT_SPEC)


def test_concept_settings_are_checked():
    from services.vlm_server.vision import ColorSlotVisionConfig

    with pytest.raises(ValueError, match=r"presence_threshold must be in \(0, 1\), got 1.5"):
        ColorSlotVisionConfig(image_size=112, hidden_size=32, presence_threshold=1.5)
    with pytest.raises(ValueError, match="concept_hidden needs height_channels"):
        ColorSlotVisionConfig(image_size=112, hidden_size=32, concept_hidden=32)
    with pytest.raises(ValueError, match="concept_hidden must be 0 or the tower's hidden_size 32"):
        ColorSlotVisionConfig(image_size=112, hidden_size=32, board_box=(0.1, 0.1, 0.9, 0.9), height_channels=8,
                              concept_hidden=16)


def test_mirrored_readers_average_each_case_with_its_mirror_image():
    from services.vlm_server.vision import ColorSlotVisionConfig

    tower = _tower(CONCEPT_SPEC)
    tower.add_upright_reader(8, 32)
    generator = torch.Generator().manual_seed(0)
    cases = {"heights": torch.rand(3, 4, 16, 20, generator=generator),
             "relations": torch.rand(3, 5, 16, 20, generator=generator),
             "upright": torch.rand(3, 4, 32, 32, generator=generator)}
    modules = {"heights": tower.height_reader, "relations": tower.pair_reader, "upright": tower.upright_reader}
    with torch.no_grad():
        for name, x in cases.items():
            once, mirrored = modules[name](x), modules[name](x.flip(-1))
            assert torch.allclose(tower.read_with(name, x), once, atol=1e-6)  # not named: read once
            assert (once - mirrored).abs().max() > 1e-4  # an untrained reader is not mirror-symmetric
            tower.config.mirrored_readers = [name]
            assert torch.allclose(tower.read_with(name, x), (once + mirrored) / 2, atol=1e-5)
            assert torch.allclose(tower.read_with(name, x), tower.read_with(name, x.flip(-1)), atol=1e-5)
            tower.config.mirrored_readers = []
    with pytest.raises(ValueError, match="mirrored_readers must be among heights, relations, upright, got eyes"):
        ColorSlotVisionConfig(image_size=112, hidden_size=32, mirrored_readers=["eyes"])
    with pytest.raises(ValueError, match="readers this tower does not have: upright"):
        ColorSlotVisionConfig(image_size=112, hidden_size=32, board_box=(0.1, 0.1, 0.9, 0.9), height_channels=8,
                              concept_hidden=32, mirrored_readers=["heights", "upright"])


def test_true_concepts_the_concept_head_and_teacher_forced_training(tmp_path):
    from orchestrator.cli import main
    from services.vlm_server.perception import (
        ConceptPretraining,
        frame_concepts,
        frame_label,
        pretrain_concepts_checkpoint,
    )
    from services.vlm_server.train import TrainConfig, train

    data = tmp_path / "data"
    assert main(["collect", "--tasks", "seeds:3-4", "--inits", "1", "--image-size", "112", "--workers", "1",
                 "--quiet", "--out", str(data)]) == 0
    torch.set_num_threads(1)
    rows = json.loads((data / "llava.json").read_text())
    row = next(r for r in rows if r["kind"] == "propose" and r["t"] > 0)
    goal_path, current_path = (str(data / p) for p in row["image"])
    label, is_goal = frame_label(current_path)
    assert not is_goal and frame_label(goal_path)[1]
    goal, current = frame_concepts(goal_path), frame_concepts(current_path)
    for color in label.colors:
        k = CLASS_NAMES.index(color)
        assert goal[k].tolist()[:5] == [1.0, 1.0, 0.0, 1.0, 0.0]  # present, in the board, not held, upright
        assert goal[k, CONCEPTS.index("top")] > 0
        for other in label.colors:  # the goal frame knows which pieces go in before this one
            assert goal[k, CONCEPTS.index(f"after {other}")] == float(label.precedes.get((other, color), False))
        facts = label.facts[color]
        assert current[k, 1:4].tolist() == [float(facts["at_goal"]), float(facts["held"]), float(facts["upright"])]
        assert (current[k, CONCEPTS.index("top")] > 0) == facts["at_goal"]
    if not all(label.facts[c]["at_goal"] for c in label.colors):  # a frame off the goal carries no relations
        assert (current[:, CONCEPTS.index(RELATIONS[0]):] == 0).all()
    absent = [CLASS_NAMES.index(c) for c in CLASS_NAMES if c not in label.colors]
    assert (goal[absent] == 0).all()
    episode = json.loads((data / "episodes" / f"{row['task']}_{row['init_seed']}.json").read_text())
    last = len(episode["steps"])  # the frame after a success's last action shows the goal
    assert episode["success"] and frame_concepts(str(data / "frames" / f"{row['task']}_{row['init_seed']}"
                                                 / f"{last:03d}.png")).equal(goal)
    with pytest.raises(ValueError, match="expected a collected frame"):
        frame_label(tmp_path / "frames" / "x" / "goal.png")

    tok = build_tokenizer()
    heights = tmp_path / "heights"
    VLMPolicy(build_tiny_model(HEIGHTS, tok, seed=1), build_processor(tok, HEIGHTS), "test").save(heights)
    settings = ConceptPretraining(data=[str(data)], held_out=str(data), states=20, held_out_states=6,
                                  held_out_from=4)
    record = pretrain_concepts_checkpoint(settings, tmp_path / "concepts", str(heights))
    assert record["settings"]["grown"] and 0 < record["held_out_states"] <= 6
    assert record["present"]["cases"] == record["held_out_states"] * len(COLORS)
    assert record["at_goal"]["cases"] == record["held_out_states"] * len(generate_board(4).pieces)
    assert 0 <= record["upright_off_goal"]["accuracy"] <= 1 and record["top_order"]["cases"] > 0
    saved = VLMPolicy.load(tmp_path / "concepts").model.model.vision_tower
    assert saved.config.concept_hidden == 32 and saved.concept_head.weight.abs().max() > 0

    config = TrainConfig(data=[str(data)], out=str(tmp_path / "vlm"), init=str(tmp_path / "concepts"),
                         epochs=1, batch_size=4, max_examples=8, held_out_from=4, eval_examples=4,
                         kinds=["propose"], teacher_concepts=True, concept_noise=0.05, tower_lr=1e-3,
                         checkpoint_every=0)
    trained = train(config, progress=False)
    assert trained["steps"] >= 1 and trained["held_out"]["states"] > 0
    after = VLMPolicy.load(tmp_path / "vlm").model.model.vision_tower.state_dict()
    before = saved.state_dict()
    assert torch.allclose(after["concept_head.weight"].float(), before["concept_head.weight"].float())  # not trained
    assert not torch.allclose(after["concept_slots"].float(), before["concept_slots"].float())  # trained
    from services.vlm_server.train import evaluate_accuracy, load_examples

    policy = VLMPolicy.load(tmp_path / "vlm")
    held_out = [e for e in load_examples([str(data)]) if e.kind == "propose" and e.task == 4]
    read, true = (evaluate_accuracy(policy, held_out, progress=False, true_concepts=t) for t in (False, True))
    assert read["states"] == true["states"] == len(held_out)
    # some readings true, the rest read: all of them true is the true concepts, one is that one only
    from services.vlm_server.train import _image

    tower = policy.model.model.vision_tower
    pixels = policy.processor.image_processor([_image(p) for p in (goal_path, current_path)],
                                              return_tensors="pt")["pixel_values"]
    truth = torch.stack([goal, current])
    assert torch.allclose(tower.read_concepts(pixels, truth, ORACLE_READINGS), truth)
    read_only, present_true = tower.read_concepts(pixels), tower.read_concepts(pixels, truth, ["present"])
    assert ((present_true[:, :, 0] > 0) == (truth[:, :, 0] > 0)).all()
    both = (read_only[..., 0] > 0) & (present_true[..., 0] > 0)
    # the facts and tops where both see the colour: the same head read them
    first_relation = CONCEPTS.index(RELATIONS[0])
    assert torch.allclose(read_only[both][:, 1:first_relation], present_true[both][:, 1:first_relation])
    partly = evaluate_accuracy(policy, held_out, progress=False, true_readings=["present", "upright"])
    assert partly["states"] == len(held_out)
    with pytest.raises(ValueError, match="readings must be among .*got colour"):
        with tower.forcing(truth, ["colour"]):
            pass
    with pytest.raises(ValueError, match="would narrow it"):
        evaluate_accuracy(policy, held_out, progress=False, true_concepts=True, true_readings=["present"])
    with pytest.raises(ValueError, match="true_concepts needs a board-concepts tower"):
        evaluate_accuracy(VLMPolicy.load(heights), held_out, progress=False, true_concepts=True)
    with pytest.raises(ValueError, match="exclude each other"):
        train(TrainConfig(**{**config.__dict__, "perception_weight": 0.5, "out": str(tmp_path / "x")}),
              progress=False)
    with pytest.raises(ValueError, match="concept_noise 0.05 needs teacher_concepts"):
        train(TrainConfig(**{**config.__dict__, "teacher_concepts": False, "out": str(tmp_path / "z")}),
              progress=False)
    with pytest.raises(ValueError, match="needs a board-concepts tower"):
        train(TrainConfig(**{**config.__dict__, "init": str(heights), "out": str(tmp_path / "y")}), progress=False)


def test_corrupted_concepts_make_the_readers_mistakes_at_the_rate_asked():
    from services.vlm_server.perception import corrupt_concepts

    true = torch.zeros(400, NUM_CLASSES, len(CONCEPTS))
    true[:, :4, CONCEPTS.index("present")] = 1.0  # four colours in every frame, the rest absent
    true[:, :4, CONCEPTS.index("upright")] = 1.0
    true[:, :4, CONCEPTS.index("top")] = 0.25
    true[:, :4, CONCEPTS.index("top_read")] = 1.0
    noisy = corrupt_concepts(true, 0.1, torch.Generator().manual_seed(0))
    assert torch.equal(corrupt_concepts(true, 0.1, torch.Generator().manual_seed(0)), noisy)  # seeded
    assert true[:, 4:].abs().sum() == 0  # the input is left alone
    present = noisy[..., CONCEPTS.index("present")]
    seen = present[:, 4:len(COLORS)].mean()  # absent colours seen
    missed = (present[:, :4] == 0).float().mean()
    assert 0.07 < seen < 0.13 and 0.07 < missed < 0.13
    kept = present[:, :4] == 1
    flipped = (noisy[:, :4, CONCEPTS.index("upright")] == 0)[kept].float().mean()
    assert 0.07 < flipped < 0.13
    tops = noisy[:, :4, CONCEPTS.index("top")][kept]
    assert 0.005 < (tops - 0.25).abs().mean() < 0.05  # off by about 0.3 voxel of 16
    assert (noisy[:, len(COLORS):] == 0).all()  # the surfaces carry nothing
    assert torch.equal(corrupt_concepts(true, 0.0, torch.Generator().manual_seed(0))[..., :5], true[..., :5])


def test_grafting_takes_the_planner_side_from_one_tower_and_the_readers_from_another():
    from services.vlm_server.model import graft_perception

    tok = build_tokenizer()
    planner, perception = build_tiny_model(CONCEPT_SPEC, tok, seed=1), build_tiny_model(CONCEPT_SPEC, tok, seed=2)
    lm_before = {k: v.clone() for k, v in planner.model.language_model.state_dict().items()}
    mine = {k: v.clone() for k, v in planner.model.vision_tower.state_dict().items()}
    theirs = perception.model.vision_tower.state_dict()
    graft_perception(planner, perception)
    grafted = planner.model.vision_tower.state_dict()
    planner_side = [k for k in grafted if k.startswith(("concept_embed.", "concept_slots", "concept_mixer."))]
    readers = [k for k in grafted if k.startswith(("concept_head.", "pair_reader.", "height_reader.", "classifier."))]
    assert planner_side and readers
    assert all(torch.equal(grafted[k], mine[k]) for k in planner_side)
    assert all(torch.equal(grafted[k], theirs[k]) for k in readers)
    assert all(torch.equal(v, lm_before[k]) for k, v in planner.model.language_model.state_dict().items())
    with pytest.raises(ValueError, match="grafting needs two board-concepts towers, the perception has"):
        graft_perception(planner, build_tiny_model(HEIGHTS, tok, seed=1))
    # an upright reader only the perception has comes with it
    with_reader = build_tiny_model(CONCEPT_SPEC, tok, seed=3)
    with_reader.model.vision_tower.add_upright_reader(8, 32)
    graft_perception(planner, with_reader)
    tower = planner.model.vision_tower
    assert (tower.config.upright_channels, tower.config.upright_crop) == (8, 32)
    assert all(torch.equal(v, with_reader.model.vision_tower.upright_reader.state_dict()[k])
               for k, v in tower.upright_reader.state_dict().items())
    # how the planner reads its readers is the planner's, whatever the perception's
    tower.config.consistent_relations, tower.config.mirrored_readers = True, ["heights"]
    graft_perception(planner, with_reader)
    assert tower.config.consistent_relations and tower.config.mirrored_readers == ["heights"]
    wider = TinyLlavaSpec(**{**CONCEPT_SPEC.__dict__, "vision_hidden": 48})
    with pytest.raises(ValueError, match=r"the same settings to graft, they differ in \[.*hidden_size"):
        graft_perception(planner, build_tiny_model(wider, tok, seed=1))


def test_grafting_one_reader_keeps_the_rest_of_the_planners_tower():
    from services.vlm_server.model import graft_perception

    tok = build_tokenizer()
    planner, perception = build_tiny_model(CONCEPT_SPEC, tok, seed=1), build_tiny_model(CONCEPT_SPEC, tok, seed=2)
    planner.model.vision_tower.add_upright_reader(8, 32)
    perception.model.vision_tower.add_upright_reader(8, 48)  # another crop: its settings come with it
    mine = {k: v.clone() for k, v in planner.model.vision_tower.state_dict().items()}
    theirs = perception.model.vision_tower.state_dict()
    graft_perception(planner, perception, ["upright"])
    tower = planner.model.vision_tower
    assert (tower.config.upright_channels, tower.config.upright_crop) == (8, 48)
    grafted = tower.state_dict()
    taken = [k for k in grafted if k.startswith("upright_reader.")]
    kept = [k for k in grafted if not k.startswith("upright_reader.")]
    assert taken and all(torch.equal(grafted[k], theirs[k]) for k in taken)
    assert all(torch.equal(grafted[k], mine[k]) for k in kept)  # the pair reader, classifier, head: the planner's
    assert not torch.equal(grafted["pair_reader.net.0.weight"], theirs["pair_reader.net.0.weight"])
    graft_perception(planner, perception, ["relations"])  # the crops agree now; the pair reader alone
    assert torch.equal(tower.state_dict()["pair_reader.net.0.weight"], theirs["pair_reader.net.0.weight"])
    assert torch.equal(tower.state_dict()["classifier.net.0.weight"], mine["classifier.net.0.weight"])
    with pytest.raises(ValueError, match="readers must be among heights, concepts, relations, upright, got eyes"):
        graft_perception(planner, perception, ["eyes"])
    with pytest.raises(ValueError, match="the perception has no upright reader"):
        graft_perception(planner, build_tiny_model(CONCEPT_SPEC, tok, seed=3), ["upright"])


def test_graft_perception_command_writes_a_loadable_checkpoint(tmp_path):
    from orchestrator.cli import main

    tok = build_tokenizer()
    for name, seed in (("planner", 1), ("perception", 2)):
        VLMPolicy(build_tiny_model(CONCEPT_SPEC, tok, seed=seed), build_processor(tok, CONCEPT_SPEC), "test").save(
            tmp_path / name)
    assert main(["graft-perception", "--planner", str(tmp_path / "planner"), "--perception",
                 str(tmp_path / "perception"), "--out", str(tmp_path / "out")]) == 0
    out = VLMPolicy.load(tmp_path / "out").model.model.vision_tower.state_dict()
    reader = VLMPolicy.load(tmp_path / "perception").model.model.vision_tower.state_dict()
    assert torch.equal(out["pair_reader.net.0.weight"], reader["pair_reader.net.0.weight"])
    assert json.loads((tmp_path / "out" / "graft_record.json").read_text())["planner"] == str(tmp_path / "planner")
    assert main(["graft-perception", "--planner", str(tmp_path / "planner"), "--perception",
                 str(tmp_path / "perception"), "--out", str(tmp_path / "one"), "--readers", "relations"]) == 0
    one = VLMPolicy.load(tmp_path / "one").model.model.vision_tower.state_dict()
    mine = VLMPolicy.load(tmp_path / "planner").model.model.vision_tower.state_dict()
    assert torch.equal(one["pair_reader.net.0.weight"], reader["pair_reader.net.0.weight"])
    assert torch.equal(one["concept_head.weight"], mine["concept_head.weight"])
    assert json.loads((tmp_path / "one" / "graft_record.json").read_text())["readers"] == ["relations"]
    with pytest.raises(SystemExit, match="graft-perception: grafting needs"):
        VLMPolicy(build_tiny_model(HEIGHTS, tok, seed=1), build_processor(tok, HEIGHTS), "test").save(tmp_path / "h")
        main(["graft-perception", "--planner", str(tmp_path / "planner"), "--perception", str(tmp_path / "h"),
              "--out", str(tmp_path / "bad")])


def test_set_readings_command_changes_how_a_checkpoint_reads_and_nothing_else(tmp_path):
    from orchestrator.cli import main

    tok = build_tokenizer()
    model = build_tiny_model(CONCEPT_SPEC, tok, seed=1)
    model.model.vision_tower.add_upright_reader(8, 32)
    VLMPolicy(model, build_processor(tok, CONCEPT_SPEC), "test").save(tmp_path / "plain")
    assert main(["set-readings", "--init", str(tmp_path / "plain"), "--out", str(tmp_path / "read"),
                 "--mirrored-readers", "upright,heights", "--consistent-relations", "yes"]) == 0
    plain, read = (VLMPolicy.load(tmp_path / name).model for name in ("plain", "read"))
    config = read.model.vision_tower.config
    assert config.mirrored_readers == ["heights", "upright"] and config.consistent_relations
    assert not plain.model.vision_tower.config.mirrored_readers
    weights = plain.state_dict()
    assert all(torch.equal(v, weights[k]) for k, v in read.state_dict().items())
    record = json.loads((tmp_path / "read" / "readings_record.json").read_text())
    assert record["mirrored_readers"] == ["heights", "upright"] and record["init"] == str(tmp_path / "plain")
    assert main(["set-readings", "--init", str(tmp_path / "read"), "--out", str(tmp_path / "again"),
                 "--mirrored-readers", "none"]) == 0  # the rest stays as it was
    again = VLMPolicy.load(tmp_path / "again").model.model.vision_tower.config
    assert again.mirrored_readers == [] and again.consistent_relations
    with pytest.raises(SystemExit, match="set-readings: mirrored_readers must be among heights, relations, "
                                         "upright, got eyes"):
        main(["set-readings", "--init", str(tmp_path / "plain"), "--out", str(tmp_path / "bad"),
              "--mirrored-readers", "eyes"])
    VLMPolicy(build_tiny_model(HEIGHTS, tok, seed=1), build_processor(tok, HEIGHTS), "test").save(tmp_path / "h")
    with pytest.raises(SystemExit, match="set-readings: the readings are a board-concepts tower's"):
        main(["set-readings", "--init", str(tmp_path / "h"), "--out", str(tmp_path / "bad"),
              "--mirrored-readers", "heights"])
    assert not (tmp_path / "bad").exists()
