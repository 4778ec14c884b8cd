"""Constrained scoring: the batched path (shared-prefix cache, one prefix tree of
candidates per request) gives the same log-probabilities as scoring every candidate
by a plain forward pass over prompt + candidate."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from services.vlm_server import prompts
from services.vlm_server.model import (
    CandidateTrie,
    ScoreRequest,
    TinyLlavaSpec,
    VLMPolicy,
    _to_pil,
    build_processor,
    build_tiny_model,
    build_tokenizer,
    candidates_for,
)

# The scoring machinery is the same for every tower; the ViT keeps these tests small
# (the colour-slot tower has its own in test_vision.py).
SPEC = TinyLlavaSpec(vision="clip", image_size=32, vision_hidden=32, vision_layers=1, text_hidden=32, text_layers=2,
                     text_heads=2)


@pytest.fixture(scope="module")
def policy() -> VLMPolicy:
    torch.set_num_threads(1)
    tok = build_tokenizer()
    model = build_tiny_model(SPEC, tok, seed=3)
    with torch.no_grad():  # an untrained model is nearly uniform; spread its outputs
        for param in model.parameters():
            param.mul_(4.0)
    return VLMPolicy(model, build_processor(tok, SPEC), "test")


def requests() -> list[ScoreRequest]:
    rng = np.random.default_rng(0)

    def image() -> np.ndarray:
        return rng.integers(0, 255, (48, 48, 3), dtype=np.uint8)

    colors_a, colors_b = ["red", "blue"], ["green", "yellow", "pink"]
    return [
        ScoreRequest(prompts.propose_prompt([], colors_a), [image(), image()], candidates_for(colors_a)),
        ScoreRequest(prompts.propose_prompt(["pick up red", "insert red", "pick up blue"], colors_b),
                     [image(), image()], candidates_for(colors_b)),
        ScoreRequest(prompts.reflect_prompt(["pick up green"], ["insert green", "pick up pink"], colors_b),
                     [image(), image(), image()], candidates_for(colors_b)),
    ]


@torch.inference_mode()
def reference_scores(policy: VLMPolicy, request: ScoreRequest) -> dict[str, float]:
    """Each candidate teacher-forced after its prompt, one full forward pass each."""
    tok = policy.tokenizer
    scores = {}
    for text in request.candidates:
        inputs = policy.processor(text=[request.prompt], images=[[_to_pil(im) for im in request.images]],
                                  return_tensors="pt")
        cand = tok(text, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
        ids = torch.cat([inputs["input_ids"], torch.tensor([cand])], dim=1)
        logits = policy.model(input_ids=ids, pixel_values=inputs["pixel_values"]).logits
        logprobs = torch.log_softmax(logits[0].float(), dim=-1)
        start = inputs["input_ids"].shape[1]
        scores[text] = float(sum(logprobs[start - 1 + k, token] for k, token in enumerate(cand)))
    return scores


def test_batched_scores_equal_one_forward_pass_per_candidate(policy):
    batch = requests()
    ranked = policy.score(batch)
    for request, got in zip(batch, ranked, strict=True):
        want = reference_scores(policy, request)
        assert sorted(text for text, _ in got) == sorted(request.candidates)
        for text, value in got:
            assert value == pytest.approx(want[text], abs=1e-4), text
        values = [value for _, value in got]
        assert values == sorted(values, reverse=True)
    assert len(policy._prefix_cache) == 1  # propose and reflect share the preamble


def test_scores_do_not_depend_on_the_batch_or_the_cached_prefix(policy):
    batch = requests()
    together = policy.score(batch)
    policy._prefix_cache.clear()
    alone = [policy.score([request])[0] for request in batch]
    for a, b in zip(together, alone, strict=True):
        assert dict(a) == pytest.approx(dict(b), abs=1e-4)


@torch.inference_mode()
def test_a_prompt_without_images_scores_alone_and_beside_ones_with_images(policy):
    """A chat with a guided_choice list and no image is a score request without
    images: alone, and batched with propose requests, it scores as one forward pass
    per candidate does."""
    tok = policy.tokenizer
    text_only = ScoreRequest("what action should be taken next ?", [], ["pick up red", "insert blue", "done"])
    want = {}
    for text in text_only.candidates:
        prompt = tok(text_only.prompt, return_tensors="pt")["input_ids"]
        cand = tok(text, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]
        logprobs = torch.log_softmax(policy.model(input_ids=torch.cat([prompt, torch.tensor([cand])], 1))
                                     .logits[0].float(), -1)
        want[text] = float(sum(logprobs[prompt.shape[1] - 1 + k, t] for k, t in enumerate(cand)))
    alone = policy.score([text_only])[0]
    mixed = policy.score([requests()[0], text_only])[1]
    assert dict(alone) == pytest.approx(want, abs=1e-4) and dict(mixed) == pytest.approx(want, abs=1e-4)


def test_candidate_trie_shares_prefixes_and_feeds_all_but_the_last_token():
    trie = CandidateTrie.build([[5, 6, 7, 1], [5, 6, 8, 1], [9, 7, 1], [3, 1]])
    assert trie.tokens == [5, 6, 7, 8, 9, 7, 3]
    assert trie.depths == [0, 1, 2, 2, 0, 1, 0]
    assert trie.paths == [[0, 1, 2], [0, 1, 3], [4, 5], [6]]
    assert trie.ancestry[3].tolist() == [True, True, False, True, False, False, False]
    assert trie.ancestry[5].tolist() == [False, False, False, False, True, True, False]


# ------------------------------------------------------------------- device and dtype


@pytest.fixture(scope="module")
def saved(policy, tmp_path_factory):
    path = tmp_path_factory.mktemp("vlm") / "tiny"
    policy.save(path, dtype=torch.float32)
    return path


def test_load_in_half_precision_scores_like_float32(policy, saved):
    from services.vlm_server.service import load_policy

    half = load_policy(saved, device="auto", dtype="bfloat16")
    assert half.model.dtype == torch.bfloat16
    assert half.device == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    assert policy.model.dtype == torch.float32  # saving did not change the policy it saved
    for want, got in zip(policy.score(requests()), half.score(requests()), strict=True):
        want, got = dict(want), dict(got)
        assert got.keys() == want.keys()
        spread = max(want.values()) - min(want.values())
        for text in want:  # bfloat16 keeps about 3 significant digits
            assert abs(got[text] - want[text]) < 0.05 * spread + 0.05, text


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_cuda_without_a_gpu_is_a_load_error_that_says_so(saved):
    from services.vlm_server.model import ModelLoadError
    from services.vlm_server.service import load_policy

    with pytest.raises(ModelLoadError, match="no CUDA GPU"):
        load_policy(saved, device="cuda")
    with pytest.raises(ModelLoadError, match="dtype must be one of"):
        load_policy(saved, dtype="float8")


def test_the_checkpoint_version_changes_with_any_weight_and_not_with_the_training_record(tmp_path):
    from services.vlm_server.model import checkpoint_version

    one, two = tmp_path / "a" / "ckpt", tmp_path / "b" / "ckpt"
    weights = bytearray(3 << 20)  # past the first megabytes too
    for path in (one, two):
        path.mkdir(parents=True)
        (path / "model.safetensors").write_bytes(bytes(weights))
        (path / "config.json").write_text("{}")
    (two / "training_record.json").write_text('{"steps": 1}')
    assert checkpoint_version(one) == checkpoint_version(two)
    weights[(5 << 19)] = 1  # one byte at 2.5 MB
    (two / "model.safetensors").write_bytes(bytes(weights))
    assert checkpoint_version(one) != checkpoint_version(two)


def test_a_deepened_language_model_scores_as_before_until_trained_and_reloads_deeper(policy, tmp_path):
    from services.vlm_server.model import deepen_language_model

    deeper = VLMPolicy(build_tiny_model(SPEC, policy.tokenizer, seed=3), policy.processor, "deeper")
    deeper.model.load_state_dict(policy.model.state_dict())
    deepen_language_model(deeper.model, 2)
    assert len(deeper.model.model.language_model.layers) == SPEC.text_layers + 2
    for want, got in zip(policy.score(requests()), deeper.score(requests()), strict=True):
        want, got = dict(want), dict(got)
        assert got.keys() == want.keys()
        assert all(abs(got[t] - want[t]) < 1e-4 for t in want)  # the new layers start as the identity

    deeper.save(tmp_path / "deeper", dtype=torch.float32)
    loaded = VLMPolicy.load(tmp_path / "deeper")
    assert loaded.model.config.text_config.num_hidden_layers == SPEC.text_layers + 2
    for want, got in zip(deeper.score(requests()), loaded.score(requests()), strict=True):
        want, got = dict(want), dict(got)
        assert all(abs(got[t] - want[t]) < 1e-4 for t in want)

    # the new layers learn: one step on the language-model loss moves their output projections and the scores
    top = loaded.model.model.language_model.layers[-1]
    inputs = loaded.processor(text=[requests()[0].prompt + " pick up red"],
                              images=[[_to_pil(im) for im in requests()[0].images]], return_tensors="pt")
    loss = loaded.model(**inputs, labels=inputs["input_ids"]).loss
    loss.backward()
    assert top.self_attn.o_proj.weight.grad.abs().sum() > 0 and top.mlp.down_proj.weight.grad.abs().sum() > 0
    with torch.no_grad():
        for param in loaded.model.parameters():
            if param.grad is not None:
                param -= 1.0 * param.grad
    loaded._prefix_cache.clear()
    moved = dict(loaded.score(requests()[:1])[0])
    assert max(abs(moved[t] - dict(deeper.score(requests()[:1])[0])[t]) for t in moved) > 1e-3

    with pytest.raises(ValueError, match="layers must be a whole number of at least 1, got 0"):
        deepen_language_model(deeper.model, 0)


def test_deepen_planner_command_writes_a_deeper_checkpoint_with_its_records(saved, tmp_path):
    import json
    import shutil

    from orchestrator.cli import main

    source = shutil.copytree(saved, tmp_path / "source")  # the module's checkpoint stays as the other tests had it
    (source / "upright_record.json").write_text('{"epochs": 1}')
    assert main(["deepen-planner", "--init", str(source), "--layers", "1", "--out", str(tmp_path / "deeper")]) == 0
    assert VLMPolicy.load(tmp_path / "deeper").model.config.text_config.num_hidden_layers == SPEC.text_layers + 1
    assert json.loads((tmp_path / "deeper" / "upright_record.json").read_text()) == {"epochs": 1}
    record = json.loads((tmp_path / "deeper" / "deepen_record.json").read_text())
    assert (record["layers_before"], record["layers_added"]) == (SPEC.text_layers, 1)
    with pytest.raises(SystemExit, match="deepen-planner: layers must be a whole number of at least 1, got -1"):
        main(["deepen-planner", "--init", str(saved), "--layers", "-1", "--out", str(tmp_path / "bad")])


def test_averaged_planners_take_the_mean_language_model_and_the_first_tower(policy, tmp_path):
    from orchestrator.cli import main

    for name, seed in (("a", 4), ("b", 5)):
        VLMPolicy(build_tiny_model(SPEC, policy.tokenizer, seed=seed), policy.processor, name).save(tmp_path / name)
    assert main(["average-planners", "--init", str(tmp_path / "a"), "--init", str(tmp_path / "b"),
                 "--out", str(tmp_path / "soup")]) == 0
    a, b, soup = (VLMPolicy.load(tmp_path / n).model.state_dict() for n in ("a", "b", "soup"))
    language = [k for k in soup if not k.startswith("model.vision_tower.")]
    tower = [k for k in soup if k.startswith("model.vision_tower.")]
    assert language and tower
    # saved in float16, as every checkpoint: the mean to within its rounding
    assert all(torch.allclose(soup[k].float(), (a[k].float() + b[k].float()) / 2, rtol=1e-3, atol=1e-4)
               for k in language)
    assert any(not torch.equal(a[k], b[k]) for k in language)  # two seeds: there was something to average
    assert all(torch.equal(soup[k], a[k]) for k in tower)
    record = json.loads((tmp_path / "soup" / "average_record.json").read_text())
    assert record["averaged"] == [str(tmp_path / "a"), str(tmp_path / "b")]
    assert VLMPolicy.load(tmp_path / "soup").score(requests())  # it loads and scores
    deeper = TinyLlavaSpec(**{**SPEC.__dict__, "text_layers": SPEC.text_layers + 1})
    VLMPolicy(build_tiny_model(deeper, policy.tokenizer, seed=6), policy.processor, "c").save(tmp_path / "c")
    with pytest.raises(SystemExit, match="average-planners: the models must share one architecture to average, "
                                         "model 1 differs from the first in"):
        main(["average-planners", "--init", str(tmp_path / "a"), "--init", str(tmp_path / "c"),
              "--out", str(tmp_path / "bad")])
    with pytest.raises(SystemExit, match="averaging needs at least two models, got 1"):
        main(["average-planners", "--init", str(tmp_path / "a"), "--out", str(tmp_path / "bad")])
    assert not (tmp_path / "bad").exists()
