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

import copy
import hashlib
import json
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from transformers import PretrainedConfig

from services.common.actions import COLORS, DONE, VERBS, legal_actions, sort_colors
from services.common.devices import MODEL_LOADING, DeviceError, pick_device

from . import prompts, vision  # importing vision registers its tower with the Auto classes

TOKENIZER_EXTRA_WORDS = (
    "[", "]", "obj", ",", ".", ":", "?", "<", ">", "none", *COLORS, DONE, *prompts.NUMBER_WORDS,
)


PREFIX_MIN_TOKENS = 8  # a shorter shared prefix is not worth a cache
PREFIX_CACHE_ENTRIES = 4  # propose and reflect share one preamble; a few spare


class PerceptionUnavailable(ValueError):
    """The checkpoint's vision tower reads no concepts, so it cannot say what a frame shows."""


class ModelLoadError(RuntimeError):
    """A checkpoint directory that cannot be loaded (missing, incomplete, wrong kind)."""


@dataclass(frozen=True)
class TinyLlavaSpec:
    """Sizes of the embedded default model (a few MB). ``vision`` names its tower in
    :data:`VISION_TOWERS`; ``patch_size`` is read by the ``clip`` tower only (the
    colour-slot tower always makes 16 tokens an image)."""

    vision: str = "color-slots"
    image_size: int = 112
    patch_size: int = 16
    vision_hidden: int = 128
    vision_layers: int = 2
    vision_heads: int = 4
    text_hidden: int = 192
    text_layers: int = 4
    text_heads: int = 4
    max_positions: int = 512

    def __post_init__(self) -> None:
        if self.vision not in VISION_TOWERS:
            raise ValueError(f"unknown vision tower {self.vision!r}; registered: {', '.join(sorted(VISION_TOWERS))}")


@dataclass(frozen=True)
class VisionTower:
    """How one kind of vision tower is configured and how the processor feeds it."""

    config: Callable[[TinyLlavaSpec], PretrainedConfig]
    processor_kwargs: Callable[[TinyLlavaSpec], dict]  # LlavaProcessor token count and image normalisation
    select_strategy: str  # LLaVA's vision_feature_select_strategy
    initialise: Callable[[object, int], object] | None = None  # (tower, seed): a start better than random


def _clip_config(spec: TinyLlavaSpec):
    from transformers import CLIPVisionConfig

    return CLIPVisionConfig(hidden_size=spec.vision_hidden, intermediate_size=2 * spec.vision_hidden,
                            num_hidden_layers=spec.vision_layers, num_attention_heads=spec.vision_heads,
                            image_size=spec.image_size, patch_size=spec.patch_size)


def _color_slot_config(spec: TinyLlavaSpec):
    return vision.ColorSlotVisionConfig(image_size=spec.image_size, hidden_size=spec.vision_hidden,
                                        num_hidden_layers=spec.vision_layers, num_attention_heads=spec.vision_heads)


def _board_slot_config(spec: TinyLlavaSpec, **options):
    if spec.image_size % 112:
        raise ValueError(f"the {spec.vision} tower needs image_size a multiple of 112 (224: the frames' own size), "
                         f"got {spec.image_size}")
    return vision.ColorSlotVisionConfig(
        image_size=spec.image_size, hidden_size=spec.vision_hidden, num_hidden_layers=spec.vision_layers,
        num_attention_heads=spec.vision_heads, mask_pool=spec.image_size // 112, shade_bins=8,
        board_box=vision.board_window(), **options)


def _board_pair_config(spec: TinyLlavaSpec, **options):
    return _board_slot_config(spec, pair_distances=(1, 3), pair_shade_bins=4, **options)


def _board_height_config(spec: TinyLlavaSpec, **options):
    return _board_pair_config(spec, height_channels=24, **options)


def _board_concept_config(spec: TinyLlavaSpec):
    return _board_height_config(spec, concept_hidden=spec.vision_hidden)


def _color_slot_processor(spec: TinyLlavaSpec) -> dict:
    return {"patch_size": spec.image_size // 4, "num_additional_image_tokens": 0,
            "image_mean": [0.0, 0.0, 0.0], "image_std": [1.0, 1.0, 1.0]}


def _pretrain_pixels(tower, seed: int):
    return vision.pretrain_pixel_classifier(tower, seed=seed)


VISION_TOWERS: dict[str, VisionTower] = {
    # the first default: a ViT from scratch (CLS token dropped by the "default" strategy)
    "clip": VisionTower(_clip_config, lambda spec: {"patch_size": spec.patch_size, "num_additional_image_tokens": 1},
                        "default"),
    # vision.py: per-colour slots over full-resolution soft masks; pixels in [0, 1], no CLS token
    "color-slots": VisionTower(_color_slot_config, _color_slot_processor, "full", _pretrain_pixels),
    # the same at the frames' full 224 px: the frame's masks at half resolution, the
    # board's window at full resolution with its own statistics, and per class a
    # histogram of face shades (issue 17: the goal's stacking order is read in the board)
    "board-slots": VisionTower(_board_slot_config, _color_slot_processor, "full", _pretrain_pixels),
    # board-slots plus, in the board's window, which colour borders which in each
    # direction per shade (vision.pair_statistics): which piece covers which in the goal
    "board-pairs": VisionTower(_board_pair_config, _color_slot_processor, "full", _pretrain_pixels),
    # board-pairs plus each colour's top read in the board's window (vision.HeightReader,
    # trained on rendered goals by `reflectvlm pretrain-heights`): the goal's order
    "board-heights": VisionTower(_board_height_config, _color_slot_processor, "full", _pretrain_pixels),
    # board-heights read into a few concepts per colour (vision.CONCEPTS: present, the
    # facts, the top, the pieces that must go in before it) from which alone the tokens
    # are made: the language model can be trained on the true concepts and runs on the
    # read ones (`pretrain-concepts`, `pretrain-relations`, `graft-perception`)
    "board-concepts": VisionTower(_board_concept_config, _color_slot_processor, "full", _pretrain_pixels),
}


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

    tower = VISION_TOWERS[spec.vision]
    kwargs = tower.processor_kwargs(spec)
    normalisation = {k: kwargs.pop(k) for k in ("image_mean", "image_std") if k in kwargs}
    image_processor = CLIPImageProcessorPil(
        size={"shortest_edge": spec.image_size},
        crop_size={"height": spec.image_size, "width": spec.image_size},
        do_center_crop=True,
        **normalisation,
    )
    return LlavaProcessor(
        image_processor=image_processor,
        tokenizer=tokenizer,
        vision_feature_select_strategy=tower.select_strategy,
        image_token=prompts.IMAGE_TOKEN,
        **kwargs,
    )


def build_tiny_model(spec: TinyLlavaSpec, tokenizer, seed: int = 0):
    from transformers import LlamaConfig, LlavaConfig, LlavaForConditionalGeneration

    tower = VISION_TOWERS[spec.vision]
    torch.manual_seed(seed)
    config = LlavaConfig(
        vision_config=tower.config(spec),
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
        vision_feature_select_strategy=tower.select_strategy,
        vision_feature_layer=-1,
        pad_token_id=tokenizer.pad_token_id,
    )
    model = LlavaForConditionalGeneration(config)
    if tower.initialise is not None:
        tower.initialise(model.model.vision_tower, seed)
    return model


def replace_vision_tower(model, processor, spec: TinyLlavaSpec, seed: int = 0):
    """``model`` with a freshly built tower of ``spec`` in place of its own, and the
    processor that feeds it; the projector and the language model are kept, so a
    trained policy keeps what it learnt from the text while it learns a new way to
    see. The new tower's width must match the projector's input."""
    from transformers import AutoModel

    kind = VISION_TOWERS[spec.vision]
    config = kind.config(spec)
    width = model.config.vision_config.hidden_size
    if config.hidden_size != width:
        raise ValueError(f"the projector takes vision features of width {width}; spec has vision_hidden "
                         f"{config.hidden_size}")
    torch.manual_seed(seed)
    tower = AutoModel.from_config(config).to(model.dtype)
    if kind.initialise is not None:
        kind.initialise(tower, seed)
    model.model.vision_tower = tower
    model.config.vision_config = config
    model.config.vision_feature_select_strategy = kind.select_strategy
    return model, build_processor(processor.tokenizer, spec)


# what a grown tower must share with the tower it grows from (its new features come last)
_GROWN_FIELDS = ("image_size", "hidden_size", "num_hidden_layers", "num_attention_heads", "conv_channels",
                 "pixel_hidden", "occupancy_grid", "global_tokens", "mask_pool", "shade_bins", "board_box")
# the features a tower can grow by, in the order they follow each other in the slot inputs
_GROWTHS = ("pair_distances", "height_channels", "concept_hidden")


def _same_setting(old, new) -> bool:
    """Equal, floats to 1e-9 (a window saved in config.json may differ in the last bit)."""
    if isinstance(old, (list, tuple)) and isinstance(new, (list, tuple)):
        return len(old) == len(new) and all(_same_setting(a, b) for a, b in zip(old, new, strict=True))
    if isinstance(old, float) or isinstance(new, float):
        return old is not None and new is not None and abs(old - new) <= 1e-9
    return old == new


def grow_vision_tower(model, processor, spec: TinyLlavaSpec):
    """``model`` with its colour-slot tower grown into ``spec``'s, which adds features
    after the ones it has: the pair statistics (``pair_distances``) and/or the height
    reader's tops (``height_channels``). Every trained weight is kept and the slot
    MLP's weights on the new features start at zero, so the grown tower gives the
    very tokens the language model was trained on until training moves them (a new
    height reader starts untrained: `reflectvlm pretrain-heights`). Returns (model,
    processor)."""
    from transformers import AutoModel

    old = model.model.vision_tower
    if not isinstance(old, vision.ColorSlotVisionModel):
        raise ValueError(f"growing a tower needs a colour-slot tower, this model has {type(old).__name__}")
    config = VISION_TOWERS[spec.vision].config(spec)
    differ = [f"{name}: {getattr(old.config, name)} -> {getattr(config, name)}" for name in _GROWN_FIELDS
              if not _same_setting(getattr(old.config, name), getattr(config, name))]
    config.board_box = old.config.board_box  # the window it was trained on, to the last bit
    added = [name for name in _GROWTHS if not getattr(old.config, name) and getattr(config, name)]
    changed = [f"{name}: {getattr(old.config, name)} -> {getattr(config, name)}" for name in _GROWTHS
               if getattr(old.config, name) and not _same_setting(getattr(old.config, name), getattr(config, name))]
    if differ or changed or not added:
        raise ValueError(f"a tower grows only by features it lacks ({', '.join(_GROWTHS)}: from none to some, "
                         f"everything else equal); {spec.vision!r} from this checkpoint's tower "
                         f"{'changes ' + '; '.join(differ + changed) if differ or changed else 'adds nothing'}")
    tower = AutoModel.from_config(config).to(model.dtype)
    weights = old.state_dict()
    first = "slot_mlp.0.weight"
    grown = torch.zeros_like(tower.state_dict()[first])
    grown[:, : weights[first].shape[1]] = weights[first]  # the new features are the last inputs
    fresh = {k: v for k, v in tower.state_dict().items() if k not in weights}  # e.g. the new height reader
    tower.load_state_dict({**fresh, **weights, first: grown})
    model.model.vision_tower = tower
    model.config.vision_config = config
    return model, build_processor(processor.tokenizer, spec)


# The board-concepts tower's planner side: what train-vlm trains on the (true) concepts.
# Everything else in the tower reads the concepts off the pixels.
_CONCEPT_PLANNER = ("concept_embed.", "concept_slots", "concept_globals", "concept_mixer.", "concept_norm.")


# The readers a graft can take alone (``graft_perception(..., readers=...)``): name -> the
# tower's module. Without a choice every tower weight but the planner side is taken.
GRAFT_READERS = {"heights": "height_reader", "concepts": "concept_head", "relations": "pair_reader",
                 "upright": "upright_reader"}


def graft_perception(planner, perception, readers: Sequence[str] = ()):
    """``planner`` (a board-concepts model trained on the true concepts) with the
    perception of ``perception`` (a board-concepts model whose readers were trained:
    pretrain-heights, -concepts, -relations): every tower weight but the concept
    embedding and mixer comes from ``perception``. So the language model and the
    readers can be trained at the same time, on their own targets. Changes
    ``planner`` in place and returns it. An upright reader the perception has (and
    the planner not, or another one) comes with it, its settings too. ``readers``
    (names in GRAFT_READERS): only these readers come from ``perception``, the rest of
    the planner's tower stays (one reader retrained, the others kept). How the planner
    reads its readers (consistent_relations, mirrored_readers) stays as it was."""
    towers = planner.model.vision_tower, perception.model.vision_tower
    for name, tower in zip(("planner", "perception"), towers, strict=True):
        if vision.lacks_concepts(tower):
            raise ValueError(f"grafting needs two board-concepts towers, the {name} has {vision.lacks_concepts(tower)}")
    unknown = sorted(set(readers) - set(GRAFT_READERS))
    if unknown:
        raise ValueError(f"readers must be among {', '.join(GRAFT_READERS)}, got {', '.join(unknown)}")
    reader = towers[1].config
    takes_upright = not readers or "upright" in readers
    if readers and takes_upright and not reader.upright_channels:
        raise ValueError("the perception has no upright reader to graft (reflectvlm pretrain-upright)")
    if takes_upright and reader.upright_channels and (reader.upright_channels, reader.upright_crop) != (
            towers[0].config.upright_channels, towers[0].config.upright_crop):
        towers[0].add_upright_reader(reader.upright_channels, reader.upright_crop)
    # how the readers' outputs are used (not weights) stays the planner's
    ignored = ("transformers_version", "_name_or_path", "consistent_relations", "mirrored_readers") + (
        () if takes_upright else ("upright_channels", "upright_crop"))
    differ = [k for k in towers[0].config.to_diff_dict() | towers[1].config.to_diff_dict()
              if k not in ignored
              and not _same_setting(getattr(towers[0].config, k, None), getattr(towers[1].config, k, None))]
    if differ:
        raise ValueError(f"the two towers must have the same settings to graft, they differ in {sorted(differ)}")
    modules = tuple(f"{GRAFT_READERS[r]}." for r in readers)
    read = {k: v.to(towers[0].slot_embedding.dtype) for k, v in towers[1].state_dict().items()
            if (k.startswith(modules) if readers else not k.startswith(_CONCEPT_PLANNER))}
    towers[0].load_state_dict({**towers[0].state_dict(), **read})
    towers[0].clear_token_cache()
    return planner


def deepen_language_model(model, layers: int):
    """``model`` with ``layers`` more decoder layers on top of its language model, each a
    copy of the top layer whose two residual branches (attention output, MLP down
    projection) start at zero: every new layer starts as the identity, so the deeper
    model scores exactly as before until it is trained (train-vlm --init). The lever for
    a planner that fits its own training states no better than held-out ones. Changes
    ``model`` in place and returns it."""
    if isinstance(layers, bool) or not isinstance(layers, int) or layers < 1:
        raise ValueError(f"layers must be a whole number of at least 1, got {layers!r}")
    language_model = model.model.language_model
    stack = language_model.layers
    for _ in range(layers):
        layer = copy.deepcopy(stack[-1])
        layer.self_attn.layer_idx = len(stack)  # its own slot in the key/value cache
        for projection in (layer.self_attn.o_proj, layer.mlp.down_proj):
            torch.nn.init.zeros_(projection.weight)
            if projection.bias is not None:
                torch.nn.init.zeros_(projection.bias)
        stack.append(layer)
    for config in (model.config.text_config, language_model.config):  # often one object; both are read
        config.num_hidden_layers = len(stack)
    return model


def average_planners(models: Sequence) -> object:
    """The first of ``models`` (LLaVA models of one architecture) with its language model
    and projector replaced by the mean of theirs, weight by weight (a model soup: the
    fine-tunes of one start, e.g. the language model trained alone on the same readers
    from two seeds or two readers, average into one that scores better than either);
    the vision tower, its readers and settings stay the first's. Changes the first in
    place and returns it."""
    if len(models) < 2:
        raise ValueError(f"averaging needs at least two models, got {len(models)}")
    states = [m.state_dict() for m in models]
    first = states[0]
    for k, other in enumerate(states[1:], 1):
        differ = sorted(set(first) ^ set(other)) + sorted(
            n for n in set(first) & set(other) if first[n].shape != other[n].shape)
        if differ:
            raise ValueError(f"the models must share one architecture to average, model {k} differs from the "
                             f"first in {differ[:5]}{' ...' if len(differ) > 5 else ''}")
    averaged = {name: (sum(state[name].float() for state in states) / len(states)).to(first[name].dtype)
                for name in first if not name.startswith("model.vision_tower.")}
    models[0].load_state_dict({**first, **averaged})
    return models[0]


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
        self._prefix_cache: dict[tuple[int, ...], object] = {}  # shared prompt prefix -> its key/value cache

    # ------------------------------------------------------------------ loading
    @property
    def device(self) -> torch.device:
        return next(self.model.parameters()).device

    @classmethod
    def load(cls, path: str | Path, dtype: torch.dtype = torch.float32, device: str | None = "cpu") -> VLMPolicy:
        """Load from a local ``save_pretrained`` directory (never a hub). A directory
        with ``adapter_config.json`` is a LoRA adapter over the base model it names.
        ``device``: ``cpu``, ``cuda`` or ``auto`` (CUDA when there is a GPU)."""
        try:
            target = pick_device(device)
        except DeviceError as exc:
            raise ModelLoadError(str(exc)) from exc
        path = Path(path)
        if not path.is_dir():
            raise ModelLoadError(f"model directory {path} does not exist (expected a save_pretrained directory)")
        adapter = path / "adapter_config.json"
        try:
            with MODEL_LOADING:
                model, processor = cls._from_pretrained(path, adapter, dtype)
        except (OSError, ValueError, KeyError) as exc:
            raise ModelLoadError(f"cannot load a LLaVA checkpoint from {path}: {exc}") from exc
        return cls(model.to(target), processor, checkpoint_version(path), str(path))

    @staticmethod
    def _from_pretrained(path: Path, adapter: Path, dtype: torch.dtype):
        from transformers import AutoProcessor, LlavaForConditionalGeneration

        if adapter.exists():
            from peft import PeftModel

            base_path = json.loads(adapter.read_text())["base_model_name_or_path"]
            base = LlavaForConditionalGeneration.from_pretrained(base_path, dtype=dtype, local_files_only=True)
            model = PeftModel.from_pretrained(base, str(path), local_files_only=True)
            return model, AutoProcessor.from_pretrained(base_path, local_files_only=True)
        model = LlavaForConditionalGeneration.from_pretrained(str(path), dtype=dtype, local_files_only=True)
        return model, AutoProcessor.from_pretrained(str(path), local_files_only=True)

    def save(self, path: str | Path, dtype: torch.dtype = torch.float16) -> None:
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        self._prefix_cache.clear()  # computed in the dtype being changed
        own = self.model.dtype
        model = self.model.to(dtype)
        try:
            model.save_pretrained(str(path), safe_serialization=True)
        finally:
            self.model = self.model.to(own)
        self.processor.save_pretrained(str(path))

    # ------------------------------------------------------------------ perception
    @torch.inference_mode()
    def read(self, images: Sequence[np.ndarray]) -> list[dict[str, dict[str, float]]]:
        """What the vision tower reads in each frame: per palette colour, its facts
        (``vision.CONCEPT_FACTS``, chances in [0, 1]; a colour read as absent reads 0
        throughout). Only a tower that reads concepts can say: others raise
        :class:`PerceptionUnavailable`."""
        tower = self.model.model.vision_tower
        if not getattr(tower.config, "concept_hidden", 0):
            raise PerceptionUnavailable(
                f"this checkpoint's vision tower ({getattr(tower.config, 'model_type', type(tower).__name__)}) reads "
                "no concepts; perception needs a concept tower (vision board-concepts, as models/vlm-default)")
        if not images:
            return []
        pixels = self.processor.image_processor([_to_pil(im) for im in images], return_tensors="pt")["pixel_values"]
        with self._lock:
            concepts = tower.read_concepts(pixels.to(self.device, dtype=self.model.dtype)).float().cpu()
        columns = [vision.CONCEPTS.index(name) for name in vision.CONCEPT_FACTS]
        return [{color: dict(zip(vision.CONCEPT_FACTS, (round(float(v), 4) for v in row[i, columns]), strict=True))
                 for i, color in enumerate(COLORS)} for row in concepts]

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
        images = [[_to_pil(im) for im in r.images] for r in requests]
        inputs = self.processor(
            text=[r.prompt for r in requests],
            images=images if any(images) else None,  # a batch of text-only prompts (a guided chat) has none
            return_tensors="pt",
            padding=True,
            padding_side="left",
        ).to(self.device, dtype=self.model.dtype)  # floats (pixels) to the model's dtype; ids stay integers
        inputs, cache = self._split_shared_prefix(inputs)
        mask = inputs["attention_mask"]  # covers the cached prefix too
        positions = (mask.cumsum(-1) - 1).clamp(min=0)
        prompt_positions = positions[:, mask.shape[1] - inputs["input_ids"].shape[1]:]
        out = self.model(**inputs, position_ids=prompt_positions, cache=cache, use_cache=True)
        last_logprobs = torch.log_softmax(out.logits[:, -1].float(), dim=-1).cpu()

        # Every request's candidates become one prefix tree, fed as one sequence
        # that continues the request's own cache: a tree node attends the prompt and
        # its ancestors only, so shared prefixes ("pick up") are computed once and no
        # cache is copied per candidate.
        trees = [CandidateTrie.build([self._candidate_ids(text) for text in r.candidates]) for r in requests]
        width = max(1, max(len(tree.tokens) for tree in trees))
        batch, prompt_len = mask.shape
        ids = torch.full((batch, width), self.tokenizer.pad_token_id, dtype=torch.long)
        depth = torch.zeros((batch, width), dtype=torch.long)
        visible = torch.zeros((batch, width, prompt_len + width), dtype=torch.bool)
        visible[:, :, :prompt_len] = mask.bool().cpu().unsqueeze(1)
        for b, tree in enumerate(trees):
            n = len(tree.tokens)
            ids[b, :n] = torch.tensor(tree.tokens, dtype=torch.long)
            depth[b, :n] = torch.tensor(tree.depths, dtype=torch.long)
            visible[b, :n, prompt_len : prompt_len + n] = torch.from_numpy(tree.ancestry)
            visible[b, n:, prompt_len:] = torch.eye(width, dtype=torch.bool)[n:]  # padding sees itself
        dtype = self.model.dtype
        additive = torch.zeros(visible.shape, dtype=dtype).masked_fill_(~visible, torch.finfo(dtype).min)
        cache = getattr(out, "cache", None) or out.past_key_values
        device = self.device
        cont = self.model(
            input_ids=ids.to(device),
            attention_mask=additive.unsqueeze(1).to(device),
            position_ids=positions[:, -1:] + 1 + depth.to(device),
            cache=cache,
            use_cache=True,
        )
        node_logprobs = torch.log_softmax(cont.logits.float(), dim=-1).cpu()  # read element by element below

        results: list[list[tuple[str, float]]] = []
        for b, (request, tree) in enumerate(zip(requests, trees, strict=True)):
            ranked = []
            for text, path in zip(request.candidates, tree.paths, strict=False):
                seq = self._candidate_ids(text)
                total = float(last_logprobs[b, seq[0]])
                for node, token in zip(path, seq[1:], strict=False):  # node k predicts token k+1
                    total += float(node_logprobs[b, node, token])
                ranked.append((text, total))
            results.append(sorted(ranked, key=lambda item: -item[1]))
        return results

    def _split_shared_prefix(self, inputs):
        """Take the text every prompt starts with (the template's preamble, up to the
        first image) out of the batch and continue its cached keys/values instead:
        about a third of each prompt, computed once per model rather than per request.
        Returns the remaining inputs (left-padded, ``attention_mask`` spanning prefix
        and rest) and the cache, or the inputs unchanged and ``None`` when the rows
        share no text prefix."""
        ids, mask = inputs["input_ids"].cpu(), inputs["attention_mask"].cpu()
        rows = [row[m.bool()].tolist() for row, m in zip(ids, mask, strict=True)]
        image_id = self.model.config.image_token_id
        shared = 0
        first = rows[0]
        while (shared < min(len(r) for r in rows) - 1 and first[shared] != image_id
               and all(r[shared] == first[shared] for r in rows)):
            shared += 1
        if shared < PREFIX_MIN_TOKENS:
            return inputs, None
        key = tuple(first[:shared])
        prefix = self._prefix_cache.get(key)
        if prefix is None:
            out = self.model(input_ids=torch.tensor([key], device=self.device), use_cache=True)
            prefix = getattr(out, "cache", None) or out.past_key_values
            if len(self._prefix_cache) >= PREFIX_CACHE_ENTRIES:
                self._prefix_cache.pop(next(iter(self._prefix_cache)))
            self._prefix_cache[key] = prefix
        cache = copy.deepcopy(prefix)
        cache.batch_repeat_interleave(len(rows))
        width = max(len(r) for r in rows) - shared
        rest = torch.full((len(rows), width), self.tokenizer.pad_token_id, dtype=torch.long)
        rest_mask = torch.zeros((len(rows), width), dtype=torch.long)
        for b, row in enumerate(rows):
            tail = row[shared:]
            rest[b, width - len(tail):] = torch.tensor(tail, dtype=torch.long)
            rest_mask[b, width - len(tail):] = 1
        remaining = dict(inputs)
        remaining["input_ids"] = rest.to(self.device)
        remaining["attention_mask"] = torch.cat([torch.ones((len(rows), shared), dtype=torch.long), rest_mask],
                                                1).to(self.device)
        return remaining, cache

    def _candidate_ids(self, text: str) -> list[int]:
        tok = self.tokenizer
        return tok(text, add_special_tokens=False)["input_ids"] + [tok.eos_token_id]

    # ------------------------------------------------------------------ text
    @torch.inference_mode()
    def generate(self, prompt: str, images: list[np.ndarray], max_new_tokens: int = 16) -> str:
        with self._lock:
            inputs = self.processor(text=[prompt], images=[[_to_pil(im) for im in images]] if images else None,
                                    return_tensors="pt").to(self.device, dtype=self.model.dtype)
            out = self.model.generate(**inputs, max_new_tokens=max_new_tokens, do_sample=False,
                                      pad_token_id=self.tokenizer.pad_token_id)
            return self.tokenizer.decode(out[0, inputs["input_ids"].shape[1]:], skip_special_tokens=True).strip()


@dataclass
class CandidateTrie:
    """The prefix tree of the candidates' token sequences, minus each one's last
    token (only predicted, never fed). ``paths[i]`` lists the nodes of candidate
    ``i`` in order; node ``k`` of a path predicts its token ``k + 1``."""

    tokens: list[int]
    depths: list[int]  # 0 for a child of the prompt
    ancestry: np.ndarray  # [node, node] bool: row attends column (itself and its ancestors)
    paths: list[list[int]]

    @classmethod
    def build(cls, sequences: Sequence[Sequence[int]]) -> CandidateTrie:
        index: dict[tuple[int, ...], int] = {}
        tokens: list[int] = []
        depths: list[int] = []
        parents: list[int] = []
        paths = []
        for seq in sequences:
            path, parent = [], -1
            for k in range(len(seq) - 1):
                key = tuple(seq[: k + 1])
                if key not in index:
                    index[key] = len(tokens)
                    tokens.append(seq[k])
                    depths.append(k)
                    parents.append(parent)
                parent = index[key]
                path.append(parent)
            paths.append(path)
        ancestry = np.zeros((len(tokens), len(tokens)), dtype=bool)
        for node, parent in enumerate(parents):  # parents precede children
            ancestry[node, node] = True
            if parent >= 0:
                ancestry[node] |= ancestry[parent]
        return cls(tokens, depths, ancestry, paths)


def candidates_for(colors: Sequence[str]) -> list[str]:
    """Every legal action for the colours, in the order the prompt lists them."""
    return legal_actions(sort_colors(colors))


def checkpoint_version(path: Path) -> str:
    """A stable id of a checkpoint: the directory name and a hash of its weights and
    settings (whole files: two checkpoints that differ only in a reader stored past
    the first megabyte got one id when only that was hashed)."""
    digest = hashlib.sha256()
    for file in sorted(path.glob("*.safetensors")) + sorted(path.glob("*.json")):
        if file.name == "training_record.json":
            continue
        digest.update(file.name.encode())
        digest.update(str(file.stat().st_size).encode())
        with open(file, "rb") as f:
            for block in iter(lambda: f.read(1 << 24), b""):
                digest.update(block)
    return f"{path.name}@{digest.hexdigest()[:12]}"
