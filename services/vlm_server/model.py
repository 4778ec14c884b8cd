"""The VLM: ``transformers`` ``LlavaForConditionalGeneration`` for both a real
LLaVA-1.5 checkpoint in a local directory (optionally with ``peft`` LoRA adapters)
and the embedded default, a small LLaVA-architecture model built from a config with
its own word-level tokenizer. One code path; only the config differs.

Decoding is constrained: every legal action string is scored under the model
(sum of token log-probabilities after the prompt, end-of-sequence included) and the
best is returned with the whole distribution, so the model never emits an invalid
action.
"""

from __future__ import annotations

import hashlib
import json
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from services.common.actions import COLORS, DONE, VERBS, legal_actions, sort_colors

from . import prompts

TOKENIZER_EXTRA_WORDS = (
    "[", "]", "obj", ",", ".", ":", "?", "<", ">", "none", *COLORS, DONE, *prompts.NUMBER_WORDS,
)


class ModelLoadError(RuntimeError):
    """A checkpoint directory that cannot be loaded (missing, incomplete, wrong kind)."""


@dataclass(frozen=True)
class TinyLlavaSpec:
    """Sizes of the embedded default model (a few MB)."""

    image_size: int = 112
    patch_size: int = 16
    vision_hidden: int = 128
    vision_layers: int = 3
    vision_heads: int = 4
    text_hidden: int = 256
    text_layers: int = 4
    text_heads: int = 4
    max_positions: int = 512


@dataclass
class ScoreRequest:
    prompt: str  # with one prompts.IMAGE_TOKEN per image
    images: list[np.ndarray]  # HxWx3 uint8, in prompt order
    candidates: list[str]


def prompt_vocabulary() -> list[str]:
    """Every word the prompts, the actions and the colours can produce."""
    text = " ".join([prompts.PROPOSE_TEMPLATE, prompts.REFLECT_TEMPLATE]).replace(prompts.IMAGE_TOKEN, " ")
    for placeholder in ("{history}", "{colors}", "{plan}", "{horizon}"):
        text = text.replace(placeholder, " ")
    for mark in "[]{}.,:?":
        text = text.replace(mark, f" {mark} ")
    words = set(text.split()) | set(TOKENIZER_EXTRA_WORDS) | {w for verb in VERBS for w in verb.split()}
    return sorted(words)


def build_tokenizer():
    """A word-level tokenizer over the prompt vocabulary (special tokens first)."""
    from tokenizers import Tokenizer, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    specials = ["<pad>", "<unk>", "<s>", "</s>", prompts.IMAGE_TOKEN]
    vocab = {token: i for i, token in enumerate(specials + prompt_vocabulary())}
    core = Tokenizer(models.WordLevel(vocab, unk_token="<unk>"))
    core.pre_tokenizer = pre_tokenizers.Sequence([pre_tokenizers.WhitespaceSplit(), pre_tokenizers.Punctuation()])
    return PreTrainedTokenizerFast(
        tokenizer_object=core,
        pad_token="<pad>",
        unk_token="<unk>",
        bos_token="<s>",
        eos_token="</s>",
        extra_special_tokens={"image_token": prompts.IMAGE_TOKEN},
    )


def build_processor(tokenizer, spec: TinyLlavaSpec):
    from transformers import CLIPImageProcessorPil, LlavaProcessor

    image_processor = CLIPImageProcessorPil(
        size={"shortest_edge": spec.image_size},
        crop_size={"height": spec.image_size, "width": spec.image_size},
        do_center_crop=True,
    )
    return LlavaProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        patch_size=spec.patch_size,
        vision_feature_select_strategy="default",
        num_additional_image_tokens=1,  # the CLS token, dropped by the "default" strategy
        image_token=prompts.IMAGE_TOKEN,
    )


def build_tiny_model(spec: TinyLlavaSpec, tokenizer, seed: int = 0):
    from transformers import CLIPVisionConfig, LlamaConfig, LlavaConfig, LlavaForConditionalGeneration

    config = LlavaConfig(
        vision_config=CLIPVisionConfig(
            hidden_size=spec.vision_hidden,
            intermediate_size=2 * spec.vision_hidden,
            num_hidden_layers=spec.vision_layers,
            num_attention_heads=spec.vision_heads,
            image_size=spec.image_size,
            patch_size=spec.patch_size,
        ),
        text_config=LlamaConfig(
            vocab_size=len(tokenizer),
            hidden_size=spec.text_hidden,
            intermediate_size=2 * spec.text_hidden,
            num_hidden_layers=spec.text_layers,
            num_attention_heads=spec.text_heads,
            num_key_value_heads=spec.text_heads,
            max_position_embeddings=spec.max_positions,
            pad_token_id=tokenizer.pad_token_id,
            bos_token_id=tokenizer.bos_token_id,
            eos_token_id=tokenizer.eos_token_id,
        ),
        image_token_id=tokenizer.convert_tokens_to_ids(prompts.IMAGE_TOKEN),
        vision_feature_select_strategy="default",
        vision_feature_layer=-1,
        pad_token_id=tokenizer.pad_token_id,
    )
    torch.manual_seed(seed)
    return LlavaForConditionalGeneration(config)


def _to_pil(image: np.ndarray) -> Image.Image:
    return Image.fromarray(np.asarray(image, dtype=np.uint8))


class VLMPolicy:
    """A loaded checkpoint: scores action candidates and generates text."""

    def __init__(self, model, processor, version: str, path: str | None = None):
        self.model = model.eval()
        self.processor = processor
        self.tokenizer = processor.tokenizer
        self.model_version = version
        self.path = path
        self._lock = threading.Lock()  # one forward pass at a time per model

    # ------------------------------------------------------------------ loading
    @classmethod
    def load(cls, path: str | Path, dtype: torch.dtype = torch.float32) -> VLMPolicy:
        """Load from a local ``save_pretrained`` directory (never a hub). A directory
        with ``adapter_config.json`` is a LoRA adapter over the base model it names."""
        from transformers import AutoProcessor, LlavaForConditionalGeneration

        path = Path(path)
        if not path.is_dir():
            raise ModelLoadError(f"model directory {path} does not exist (expected a save_pretrained directory)")
        adapter = path / "adapter_config.json"
        try:
            if adapter.exists():
                from peft import PeftModel

                base_path = json.loads(adapter.read_text())["base_model_name_or_path"]
                base = LlavaForConditionalGeneration.from_pretrained(base_path, dtype=dtype, local_files_only=True)
                model = PeftModel.from_pretrained(base, str(path), local_files_only=True)
                processor = AutoProcessor.from_pretrained(base_path, local_files_only=True)
            else:
                model = LlavaForConditionalGeneration.from_pretrained(str(path), dtype=dtype, local_files_only=True)
                processor = AutoProcessor.from_pretrained(str(path), local_files_only=True)
        except (OSError, ValueError, KeyError) as exc:
            raise ModelLoadError(f"cannot load a LLaVA checkpoint from {path}: {exc}") from exc
        return cls(model, processor, checkpoint_version(path), str(path))

    def save(self, path: str | Path, dtype: torch.dtype = torch.float16) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        model = self.model.to(dtype)
        try:
            model.save_pretrained(str(path), safe_serialization=True)
        finally:
            self.model = self.model.to(torch.float32)
        self.processor.save_pretrained(str(path))

    # ------------------------------------------------------------------ scoring
    @torch.inference_mode()
    def score(self, requests: Sequence[ScoreRequest]) -> list[list[tuple[str, float]]]:
        """Log-probability of every candidate of every request, best first. The
        prompts run as one batch; then every candidate continues its prompt's
        key/value cache, all candidates of all requests in one more batch."""
        if not requests:
            return []
        with self._lock:
            return self._score(list(requests))

    def _score(self, requests: list[ScoreRequest]) -> list[list[tuple[str, float]]]:
        tok = self.tokenizer
        inputs = self.processor(
            text=[r.prompt for r in requests],
            images=[[_to_pil(im) for im in r.images] for r in requests],
            return_tensors="pt",
            padding=True,
            padding_side="left",
        )
        mask = inputs["attention_mask"]
        positions = (mask.cumsum(-1) - 1).clamp(min=0)
        out = self.model(**inputs, position_ids=positions, use_cache=True)
        last_logprobs = torch.log_softmax(out.logits[:, -1].float(), dim=-1)

        rows, texts, cand_ids = [], [], []
        for b, request in enumerate(requests):
            for text in request.candidates:
                rows.append(b)
                texts.append(text)
                cand_ids.append(tok(text, add_special_tokens=False)["input_ids"] + [tok.eos_token_id])
        width = max(len(ids) for ids in cand_ids)
        ids = torch.full((len(cand_ids), width), tok.pad_token_id, dtype=torch.long)
        cand_mask = torch.zeros((len(cand_ids), width), dtype=torch.long)
        for i, seq in enumerate(cand_ids):
            ids[i, : len(seq)] = torch.tensor(seq)
            cand_mask[i, : len(seq)] = 1
        index = torch.tensor(rows)
        cache = getattr(out, "cache", None) or out.past_key_values
        cache.reorder_cache(index)
        start = positions[index, -1:] + 1
        cont = self.model(
            input_ids=ids,
            attention_mask=torch.cat([mask[index], cand_mask], dim=1),
            position_ids=start + torch.arange(width).unsqueeze(0),
            cache=cache,
            use_cache=True,
        )
        logprobs = torch.log_softmax(cont.logits.float(), dim=-1)
        first = last_logprobs[index].gather(1, ids[:, :1]).squeeze(1)
        rest = logprobs[:, :-1].gather(2, ids[:, 1:].unsqueeze(-1)).squeeze(-1) * cand_mask[:, 1:]
        totals = (first + rest.sum(dim=1)).tolist()

        results: list[list[tuple[str, float]]] = [[] for _ in requests]
        for request_index, text, total in zip(rows, texts, totals):
            results[request_index].append((text, float(total)))
        return [sorted(r, key=lambda item: -item[1]) for r in results]

    # ------------------------------------------------------------------ text
    @torch.inference_mode()
    def generate(self, prompt: str, images: list[np.ndarray], max_new_tokens: int = 16) -> str:
        with self._lock:
            inputs = self.processor(text=[prompt], images=[[_to_pil(im) for im in images]] if images else None,
                                    return_tensors="pt")
            out = self.model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False,
                                      pad_token_id=self.tokenizer.pad_token_id)
            return self.tokenizer.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True).strip()


def candidates_for(colors: Sequence[str]) -> list[str]:
    """Every legal action for the colours, in the order the prompt lists them."""
    return legal_actions(sort_colors(colors))


def checkpoint_version(path: Path) -> str:
    """A stable id of a checkpoint: the directory name and a hash of its weights."""
    digest = hashlib.sha256()
    for file in sorted(path.glob("*.safetensors")) + sorted(path.glob("*.json")):
        if file.name == "training_record.json":
            continue
        digest.update(file.name.encode())
        digest.update(str(file.stat().st_size).encode())
        with open(file, "rb") as f:
            digest.update(f.read(1 << 20))
    return f"{path.name}@{digest.hexdigest()[:12]}"
