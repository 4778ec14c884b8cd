"""Training on LLaVA-format data: labels on the answer only, checkpoints that reload
and serve with identical scores, accuracy against the expert's acceptable set."""

from __future__ import annotations

import json
import math
import re
import time
from collections import Counter
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from PIL import Image

from services.common.images import encode_image
from services.common.settings import VLMServerSettings
from services.common.training_log import read_metrics
from services.vlm_server import prompts
from services.vlm_server.app import create_vlm_app
from services.vlm_server.model import ScoreRequest, VLMPolicy, candidates_for
from services.vlm_server.train import (
    Example,
    TrainConfig,
    collate,
    count_revision,
    evaluate_accuracy,
    load_examples,
    loss_sharing_prefix,
    plan_choice_summary,
    revision_summary,
    train,
    training_sets,
)
from tests.helpers import serve_app

SPEC = dict(image_size=32, vision_hidden=32, vision_layers=1, text_hidden=32, text_layers=1, text_heads=2)
COLORS = ["red", "blue"]


def write_dataset(root: Path, n: int = 12) -> Path:
    """A small LLaVA-format set: half the boards below seed 900 (train), half above."""
    rng = np.random.default_rng(0)
    rows = []
    for i in range(n):
        paths = []
        for k in range(2):
            name = f"img{i}_{k}.png"
            Image.fromarray(rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)).save(root / name)
            paths.append(name)
        answer = "insert red" if i % 2 else "pick up blue"
        rows.append({
            "id": str(i), "image": paths, "kind": "propose", "task": 5 if i < n // 2 else 950,
            "acceptable": [answer], "init_seed": 0, "t": i,
            "conversations": [{"from": "human", "value": prompts.propose_prompt(["pick up red"], COLORS)},
                              {"from": "gpt", "value": answer}],
        })
    (root / "llava.json").write_text(json.dumps(rows))
    return root


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    torch.set_num_threads(1)
    data = write_dataset(tmp_path_factory.mktemp("data"))
    out = tmp_path_factory.mktemp("ckpt") / "vlm"
    record = train(TrainConfig(data=[str(data)], out=str(out), epochs=3, batch_size=4, spec=SPEC, threads=1,
                               eval_examples=6), progress=False)
    return data, out, record


def test_labels_cover_the_answer_and_end_of_sequence_only(trained):
    data, out, _ = trained
    policy = VLMPolicy.load(out)
    batch = load_examples([data])[:3]
    inputs = collate(policy.processor, batch)
    tok = policy.tokenizer
    for row, example in enumerate(batch):
        supervised = inputs["labels"][row][inputs["labels"][row] != -100].tolist()
        assert tok.decode(supervised[:-1]) == example.answer
        assert supervised[-1] == tok.eos_token_id


def test_sharing_the_prompt_prefix_gives_the_plain_loss_and_gradients(trained):
    data, out, _ = trained
    policy = VLMPolicy.load(out)
    model = policy.model.train()
    inputs = collate(policy.processor, load_examples([data])[:4])
    plain = model(**inputs).loss
    plain.backward()
    plain_grads = {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}
    model.zero_grad()
    shared = loss_sharing_prefix(model, inputs)
    shared.backward()
    assert abs(shared.item() - plain.item()) < 1e-4
    for name, grad in plain_grads.items():
        assert torch.allclose(model.get_parameter(name).grad, grad, atol=1e-5), name


def test_record_and_checkpoint(trained):
    _, out, record = trained
    saved = json.loads((out / "training_record.json").read_text())
    assert saved["steps"] == record["steps"] > 0
    assert saved["data"]["train_examples"] == 6 and saved["held_out"]["states"] == 6
    assert (out / "model.safetensors").exists() and saved["model_version"].startswith("vlm@")
    # what the weights were computed with: they differ across CPU kernels and library versions
    assert saved["libraries"]["torch"] == torch.__version__
    assert saved["machine"]["torch_cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    assert "git_commit" in saved


def cosine_after_warmup(step: int, total: int, warmup: float = 0.03) -> float:
    """train()'s learning-rate factor at optimizer step ``step`` (0-based)."""
    ramp = max(1, int(warmup * total))
    return (step + 1) / ramp if step < ramp else 0.5 * (1 + math.cos(math.pi * (step - ramp) / max(1, total - ramp)))


def test_every_step_writes_its_loss_and_learning_rates_and_the_end_its_held_out_metrics(trained):
    _, out, record = trained
    rows = read_metrics(out / "metrics.jsonl")
    assert rows[0]["event"] == "start" and rows[0]["trainer"] == "vlm" and rows[0]["total_steps"] == record["steps"]
    assert rows[0]["config"] == record["config"]
    steps = [r for r in rows if "loss" in r]
    total = record["steps"]
    assert [r["step"] for r in steps] == list(range(1, total + 1))
    assert np.mean([r["loss"] for r in steps]) == pytest.approx(record["final_loss"], rel=1e-6)  # its last <= 50
    for row in steps:
        expected = 1e-3 * cosine_after_warmup(row["step"] - 1, total)
        assert row["lr"] == pytest.approx({"lm": expected, "tower": expected}), row
    (final,) = [r for r in rows if "eval" in r]
    assert final["step"] == total and final["eval"]["accuracy"] == pytest.approx(record["held_out"]["accuracy"])
    assert final["eval"]["states"] == record["held_out"]["states"] == 6
    assert not (out / "resume").exists() and (out / "metrics.jsonl").exists()  # the curves outlive the run


def test_held_out_metrics_every_k_steps_leave_the_training_as_it_was(trained, tmp_path):
    from safetensors.torch import load_file

    data, out, record = trained
    evaluated = train(TrainConfig(data=[str(data)], out=str(tmp_path / "k2"), epochs=3, batch_size=4, spec=SPEC,
                                  threads=1, eval_examples=6, eval_every=2), progress=False)
    rows = read_metrics(tmp_path / "k2" / "metrics.jsonl")
    evals = [r for r in rows if "eval" in r]
    assert [r["step"] for r in evals] == [2, 4, 6] and record["steps"] == 6  # the last step's is the final one
    assert all(r["eval"]["states"] == 6 and 0 <= r["eval"]["accuracy"] <= 1 for r in evals)
    # scoring in between draws no random number and leaves no gradient: the same losses and weights
    plain = [r["loss"] for r in read_metrics(out / "metrics.jsonl") if "loss" in r]
    assert [r["loss"] for r in rows if "loss" in r] == pytest.approx(plain, rel=1e-4)
    assert evaluated["final_loss"] == pytest.approx(record["final_loss"], rel=1e-4)
    a, b = load_file(str(out / "model.safetensors")), load_file(str(tmp_path / "k2" / "model.safetensors"))
    assert max(float(((a[k].float() - b[k].float()).abs() - 2e-3 * a[k].float().abs()).max()) for k in a) < 1e-5
    with pytest.raises(ValueError, match="eval_every must be >= 0"):
        TrainConfig(data=[str(data)], out=str(tmp_path / "x"), eval_every=-1)


def test_train_vlm_reports_to_tensorboard_and_refuses_an_unknown_reporter(trained, tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from orchestrator.cli import main

    data, _, _ = trained
    out = tmp_path / "tb"
    spec = [x for k, v in SPEC.items() for x in ("--spec", f"{k}={v}")]
    assert main(["train-vlm", "--data", str(data), "--out", str(out), "--epochs", "2", "--batch-size", "4",
                 "--lr", "1e-3", "--tower-lr", "5e-4", "--eval-states", "2", "--threads", "1", "--quiet", *spec,
                 "--report-to", "tensorboard"]) == 0
    rows = [r for r in read_metrics(out / "metrics.jsonl") if "loss" in r]
    events = EventAccumulator(str(out / "tensorboard"))
    events.Reload()
    loss = events.Scalars("loss")
    assert [e.step for e in loss] == [r["step"] for r in rows] == [1, 2, 3, 4]
    assert [e.value for e in loss] == pytest.approx([r["loss"] for r in rows], rel=1e-6)
    factors = [cosine_after_warmup(s, 4) for s in range(4)]
    assert [e.value for e in events.Scalars("lr/lm")] == pytest.approx([1e-3 * f for f in factors])
    assert [e.value for e in events.Scalars("lr/tower")] == pytest.approx([5e-4 * f for f in factors])
    (accuracy,) = events.Scalars("eval/accuracy")
    record = json.loads((out / "training_record.json").read_text())
    assert accuracy.step == 4 and accuracy.value == pytest.approx(record["held_out"]["accuracy"])
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["train-vlm", "--data", str(data), "--out", str(out), "--report-to", "wandb"])
    assert re.search(r"--report-to: invalid choice: 'wandb' \(choose from '?tensorboard'?\)", capsys.readouterr().err)


def test_a_frozen_tower_reads_each_frame_once_and_trains_as_a_tower_read_every_step(trained, tmp_path,
                                                                                   monkeypatch):
    """``tower_lr=0``: the tower's tokens are computed once per distinct frame (every
    example here is seen 3 times), and the run trains the language model as a run
    that reads every frame afresh at every step with the tower's weights held."""
    from services.vlm_server.train import _base_model
    from services.vlm_server.vision import ColorSlotVisionModel

    data, init, _ = trained
    reads = []
    real_tokens = ColorSlotVisionModel._tokens
    monkeypatch.setattr(ColorSlotVisionModel, "_tokens",
                        lambda self, pv: reads.append(len(pv)) or real_tokens(self, pv))

    def run(out: Path) -> dict:
        reads.clear()
        return train(TrainConfig(data=[str(data)], out=str(out), init=str(init), epochs=3, batch_size=4, lr=1e-3,
                                 tower_lr=0.0, threads=1, eval_examples=0), progress=False)

    frozen = run(tmp_path / "frozen")
    frozen_reads = sum(reads)
    monkeypatch.setattr(ColorSlotVisionModel, "freeze", lambda self: self.requires_grad_(False))  # no cache
    afresh = run(tmp_path / "afresh")
    frames = {p for e in load_examples([data]) if e.task < 900 for p in e.images}
    assert frozen_reads == len(frames) and sum(reads) == 3 * len(frames)  # read once, against once an epoch
    losses = [[r["loss"] for r in read_metrics(tmp_path / name / "metrics.jsonl") if "loss" in r]
              for name in ("frozen", "afresh")]
    assert losses[0] == pytest.approx(losses[1], rel=1e-4)
    weights = [VLMPolicy.load(tmp_path / name).model for name in ("frozen", "afresh")]
    for a, b in zip(weights[0].state_dict().values(), weights[1].state_dict().values(), strict=True):
        assert torch.allclose(a.float(), b.float(), rtol=2e-3, atol=1e-5)
    start = _base_model(VLMPolicy.load(init).model).model.vision_tower.state_dict()
    moved = _base_model(weights[0]).model.vision_tower.state_dict()
    assert all(torch.equal(start[k], moved[k]) for k in start)  # the tower is as it was
    assert frozen["final_loss"] == pytest.approx(afresh["final_loss"], rel=1e-4)


def test_reload_and_reload_through_the_server_give_identical_scores(trained):
    data, out, _ = trained
    example = load_examples([data])[0]
    images = [np.asarray(Image.open(p).convert("RGB")) for p in example.images]
    request = ScoreRequest(example.prompt, images, candidates_for(COLORS))
    first = VLMPolicy.load(out).score([request])[0]
    second = VLMPolicy.load(out).score([request])[0]
    assert_same_scores(first, second)
    settings = VLMServerSettings(checkpoint=str(out), max_wait_ms=0)
    with serve_app(create_vlm_app(settings)) as url:
        deadline = time.monotonic() + 30
        while httpx.get(f"{url}/readyz").status_code != 200 and time.monotonic() < deadline:
            time.sleep(0.1)
        body = {"goal_image": encode_image(images[0]).model_dump(), "image": encode_image(images[1]).model_dump(),
                "history": ["pick up red"], "colors": COLORS}
        served = httpx.post(f"{url}/v1/propose", json=body, timeout=30).json()
    assert_same_scores([(c["action"], c["logprob"]) for c in served["candidates"]], first)


# Two correct runs differ in the last bits (the server and this process use other
# thread counts, so other reduction orders: a 1-ulp gap at -13.2 was seen on an AMD
# EPYC). Another checkpoint or prompt moves the scores by far more than this.
SCORE_TOLERANCE = 1e-4


def assert_same_scores(got: list[tuple[str, float]], expected: list[tuple[str, float]]) -> None:
    """The same candidates with the same log-probabilities to SCORE_TOLERANCE (the
    order may differ only between candidates whose scores are that close)."""
    assert sorted(a for a, _ in got) == sorted(a for a, _ in expected)
    expected_by_action = dict(expected)
    gaps = {action: abs(score - expected_by_action[action]) for action, score in got}
    assert max(gaps.values()) <= SCORE_TOLERANCE, gaps
    ranked = [score for _, score in got]
    assert all(a >= b - SCORE_TOLERANCE for a, b in zip(ranked, ranked[1:], strict=False)), got


def test_score_comparison_tolerates_last_bits_and_catches_real_differences():
    scores = [("insert red", -0.5), ("pick up blue", -13.211354732513428)]
    assert_same_scores([("insert red", -0.5), ("pick up blue", -13.211355209350586)], scores)
    with pytest.raises(AssertionError):
        assert_same_scores([("insert red", -0.5), ("pick up blue", -13.2)], scores)
    with pytest.raises(AssertionError):
        assert_same_scores([("insert red", -0.5)], scores)


def test_accuracy_counts_acceptable_and_exact(trained):
    data, out, _ = trained
    examples = load_examples([data])
    metrics = evaluate_accuracy(VLMPolicy.load(out), examples, progress=False)
    assert metrics["states"] == len(examples)
    assert 0 <= metrics["exact_match"] <= metrics["accuracy"] <= 1
    assert set(metrics["by_verb"]) <= {"insert", "pick up"}
    assert metrics["pick_up_by_regime"] == {}  # these states carry no perception labels (test_perception's do)


def test_accuracy_split_scores_the_prefix_and_the_rest_as_separate_runs_would(trained):
    data, out, _ = trained
    examples = load_examples([data])
    policy = VLMPolicy.load(out)
    split = 8  # one batch: the parts alone are scored in the same batches as the whole
    assert len(examples) > split
    metrics = evaluate_accuracy(policy, examples, progress=False, split_at=split)
    whole = evaluate_accuracy(policy, examples, progress=False)
    assert {k: metrics[k] for k in whole} == whole
    for name, part in ((f"first_{split}", examples[:split]), (f"after_{split}", examples[split:])):
        alone = evaluate_accuracy(policy, part, progress=False)
        assert metrics["parts"][name] == {k: alone[k] for k in metrics["parts"][name]}
        assert metrics["parts"][name]["states"] == len(part)
    for bad in (0, len(examples)):
        with pytest.raises(ValueError, match="split_at must leave states on both sides"):
            evaluate_accuracy(policy, examples, progress=False, split_at=bad)


def test_a_reflect_example_gives_back_its_plan_and_a_propose_example_none():
    plan = ["pick up red", "insert red", "put down blue"]
    reflect = Example(prompts.reflect_prompt(["pick up blue"], plan, COLORS), ["g", "c", "f"], "insert red",
                      "reflect", 5, ["insert red"])
    propose = Example(prompts.propose_prompt(["pick up blue"], COLORS), ["g", "c"], "insert red", "propose", 5,
                      ["insert red"])
    assert reflect.plan == plan
    assert propose.plan == []
    assert prompts.plan_in_prompt(prompts.reflect_prompt([], [], COLORS)) == []  # an empty plan reads "none"


def test_revisions_are_counted_by_what_they_did_to_the_proposal():
    counts = Counter()
    count_revision(counts, "pick up red", "pick up red", ["pick up red"])  # kept, right
    count_revision(counts, "pick up red", "pick up blue", ["pick up blue"])  # fixed
    count_revision(counts, "pick up red", "insert red", ["pick up red"])  # broken
    count_revision(counts, "pick up red", "insert red", ["put down red"])  # wrong to wrong
    count_revision(counts, "insert red", "insert red", ["put down red"])  # kept, wrong
    summary = revision_summary(counts)
    assert summary == {"states": 5, "proposed_accuracy": 0.4, "revised": 0.6, "fixed": 1, "broken": 1,
                       "wrong_to_wrong": 1}


def test_a_revision_gated_by_its_margin_keeps_the_proposal_below_it():
    counts = Counter()
    count_revision(counts, "pick up red", "pick up blue", ["pick up blue"], margin=3.0)  # fixed, clears 0.5-2
    count_revision(counts, "pick up red", "insert red", ["pick up red"], margin=0.7)  # broken, only past 0.5
    count_revision(counts, "insert red", "insert red", ["insert red"], margin=0.0)  # kept, right
    count_revision(counts, "insert red", "put down red", ["pick up red"], margin=9.0)  # wrong to wrong
    gated = revision_summary(counts)["gated_accuracy"]
    assert gated == {"0.5": 0.5, "1.0": 0.75, "2.0": 0.75, "4.0": 0.5}
    assert "gated_accuracy" not in revision_summary(Counter({"states": 1}))


def test_each_plan_choice_rule_is_scored_over_the_states_whose_plans_were_reflected_on():
    red, blue = "pick up red", "pick up blue"
    states = [([blue], [(red, {red: -0.1, blue: -2.0}), (blue, {red: -3.0, blue: -0.1})]),  # only sum and self fix
              ([red], [(red, {red: -0.1, blue: -2.0})])]
    summary = plan_choice_summary(states)
    assert summary["states"] == 2 and summary["plans_per_state"] == 1.5 and summary["some_first_right"] == 1.0
    assert summary["accuracy"]["first"] == 0.5 and summary["accuracy"]["kept"] == 0.5
    assert summary["accuracy"]["sum"] == 1.0 and summary["accuracy"]["self"] == 1.0


def test_lora_fine_tune_saves_an_adapter_that_loads_over_its_base(trained, tmp_path):
    data, base, _ = trained
    out = tmp_path / "lora"
    train(TrainConfig(data=[str(data)], out=str(out), init=str(base), lora=True, lora_rank=4, epochs=1,
                      batch_size=4, threads=1, eval_examples=2), progress=False)
    assert (out / "adapter_config.json").exists() and not (out / "model.safetensors").exists()
    adapted = VLMPolicy.load(out)
    example = load_examples([data])[0]
    images = [np.asarray(Image.open(p).convert("RGB")) for p in example.images]
    ranked = adapted.score([ScoreRequest(example.prompt, images, candidates_for(COLORS))])[0]
    assert {a for a, _ in ranked} == set(candidates_for(COLORS))


def test_an_interrupted_run_resumes_to_the_same_weights(trained, tmp_path, monkeypatch):
    from safetensors.torch import load_file

    from services.vlm_server import train as train_module

    data, _, _ = trained

    def config(out):
        return TrainConfig(data=[str(data)], out=str(out), epochs=4, batch_size=2, spec=SPEC, threads=1,
                           eval_examples=2, checkpoint_every=3)

    train(config(tmp_path / "straight"), progress=False)

    calls = {"n": 0}
    real_collate = train_module.collate

    def crash_at_step_eight(processor, batch, frames=None):
        calls["n"] += 1
        if calls["n"] == 8:
            raise KeyboardInterrupt("killed")
        return real_collate(processor, batch, frames)

    monkeypatch.setattr(train_module, "collate", crash_at_step_eight)
    with pytest.raises(KeyboardInterrupt):
        train(config(tmp_path / "resumed"), progress=False)
    assert json.loads((tmp_path / "resumed" / "resume" / "progress.json").read_text())["step"] == 6
    monkeypatch.setattr(train_module, "collate", real_collate)
    record = train(config(tmp_path / "resumed"), progress=False)

    assert record["steps"] == 12 and not (tmp_path / "resumed" / "resume").exists()
    straight = load_file(str(tmp_path / "straight" / "model.safetensors"))
    resumed = load_file(str(tmp_path / "resumed" / "model.safetensors"))
    assert straight.keys() == resumed.keys()
    # The same weights up to the last bit of fp16 (seen: 1 ulp in a few weights). A
    # resume that lost or repeated a step, or a gradient left over from building the
    # model (the pixel classifier's start once did), moves weights by about a learning
    # rate (1e-3 here) whatever their size; this allows 1e-5 plus 2 ulp of each weight.
    differ = {k: float(((straight[k].float() - resumed[k].float()).abs()
                        - 2e-3 * straight[k].float().abs()).max()) for k in straight}
    assert max(differ.values()) < 1e-5, {k: v for k, v in differ.items() if v >= 1e-5}
    # the curves: step 7, written after the point at 6 before the crash, once; each step's loss the straight run's
    straight_steps, resumed_rows = (read_metrics(tmp_path / name / "metrics.jsonl") for name in ("straight", "resumed"))
    straight_steps, resumed_steps = ([r for r in rows if "loss" in r] for rows in (straight_steps, resumed_rows))
    assert [r["step"] for r in resumed_steps] == [r["step"] for r in straight_steps] == list(range(1, 13))
    assert [r["loss"] for r in resumed_steps] == pytest.approx([r["loss"] for r in straight_steps], rel=1e-4)
    assert [r["from_step"] for r in resumed_rows if r.get("event") == "resume"] == [6]

    with pytest.raises(ValueError, match="another training configuration"):
        (tmp_path / "other").mkdir()
        train_module._save_progress(tmp_path / "other" / "resume", config(tmp_path / "x"), *_trainer(), 1, [], 0.0)
        train(TrainConfig(data=[str(data)], out=str(tmp_path / "other"), epochs=1, batch_size=2, spec=SPEC,
                          threads=1, eval_examples=2), progress=False)


def _trainer():
    from services.vlm_server.model import TinyLlavaSpec, build_tiny_model, build_tokenizer

    model = build_tiny_model(TinyLlavaSpec(**SPEC), build_tokenizer())
    optimizer = torch.optim.AdamW(model.parameters())
    return model, optimizer, torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)


def test_replay_cap_draws_the_replayed_sets_down_and_keeps_the_rest_whole(tmp_path):
    expert = write_dataset((tmp_path / "expert").mkdir() or tmp_path / "expert", n=12)  # 6 train, 6 held out
    new = write_dataset((tmp_path / "new").mkdir() or tmp_path / "new", n=8)  # 4 train, 4 held out
    base = dict(data=[str(expert), str(new)], out=str(tmp_path / "out"))
    whole, held = training_sets(TrainConfig(**base))
    assert len(whole) == 10 and len(held) == 10
    capped, capped_held = training_sets(TrainConfig(**base, replay_data=[str(expert)], replay_examples=2))
    roots = [Path(e.images[0]).parent.name for e in capped]
    assert roots.count("expert") == 2 and roots.count("new") == 4
    assert len(capped_held) == 10  # held-out examples are never drawn down
    again, _ = training_sets(TrainConfig(**base, replay_data=[str(expert)], replay_examples=2))
    assert [e.images for e in again] == [e.images for e in capped]  # the seed fixes the draw
    with pytest.raises(ValueError, match="replay_data must be a subset of data"):
        training_sets(TrainConfig(**base, replay_data=[str(tmp_path / "elsewhere")], replay_examples=2))


def test_train_settings_out_of_range_say_what_was_expected(tmp_path):
    from orchestrator.cli import main
    from services.vlm_server.train import TrainConfig

    for field, value, message in (("lr", 0.0, "lr must be > 0, got 0.0"),
                                  ("tower_lr", -1e-4, "tower_lr must be >= 0 (0: the tower stays as it is)"),
                                  ("epochs", 0, "epochs must be > 0, got 0"),
                                  ("batch_size", 0, "batch_size must be >= 1, got 0")):
        with pytest.raises(ValueError, match=re.escape(message)):
            TrainConfig(data=[str(tmp_path)], out=str(tmp_path / "out"), **{field: value})
    assert TrainConfig(data=[str(tmp_path)], out=str(tmp_path / "out"), tower_lr=0.0).tower_lr == 0.0
    with pytest.raises(SystemExit, match=re.escape("train-vlm: tower_lr must be >= 0")):
        main(["train-vlm", "--data", str(tmp_path), "--out", str(tmp_path / "out"), "--tower-lr", "-1"])
