"""Behaviour cloning of the VLM on LLaVA-format conversation data (full fine-tune or
LoRA), with a held-out split by board, ``save_pretrained`` checkpoints and a record
of data, config and time beside each checkpoint.

The loss is the paper's: cross-entropy on the answer tokens (the expert action)
after the propose or reflect prompt; the prompt tokens are not supervised.
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import re
import threading
import time
from collections import Counter
from collections.abc import Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from torch import nn
from tqdm import tqdm

from services.common.actions import parse_action
from services.common.plan_choice import PLAN_CHOICES, choose
from services.common.provenance import provenance
from services.common.resume import (
    TrainingStopped,
    optimizer_tensors,
    read_resume_point,
    remove_resume_point,
    restore_optimizer,
    write_resume_point,
)
from services.common.training_log import ROWS_KEY, TrainingLog
from services.sim_worker.assembly.tasksets import HELD_OUT_FROM, is_held_out

from .model import (
    ScoreRequest,
    TinyLlavaSpec,
    VLMPolicy,
    build_processor,
    build_tiny_model,
    build_tokenizer,
    candidates_for,
)
from .prompts import plan_in_prompt

_COLORS_IN_PROMPT = re.compile(r"following list: ([a-z, ]+)\.")


@dataclass
class TrainConfig:
    data: list[str]
    out: str
    init: str | None = None  # a checkpoint directory to start from; None builds the embedded default
    lora: bool = False
    lora_rank: int = 16
    epochs: float = 1.0
    batch_size: int = 16
    lr: float = 1e-3
    weight_decay: float = 0.0
    warmup: float = 0.03
    held_out_from: int = HELD_OUT_FROM  # task seeds >= this (in the training range) are held out
    eval_examples: int = 2000
    seed: int = 0
    threads: int = 2
    max_examples: int = 0
    # DAgger's replay: examples of these data dirs (training boards only) are drawn down
    # to replay_examples in all, so a round's new samples are not drowned by the expert's
    replay_data: list[str] = field(default_factory=list)
    replay_examples: int = 0  # 0: replay_data used whole
    spec: dict = field(default_factory=dict)
    checkpoint_every: int = 200  # steps between resume points (a rerun continues from the last)
    # steps between held-out evaluations during training (the first PERIODIC_EVAL_STATES of
    # the held-out propose states, written to metrics.jsonl for the curves); 0: at the end only
    eval_every: int = 200
    # perception.py: weight of the slot read-out loss (facts per colour, must-precede pairs)
    # beside the answer loss; 0 trains on the answers alone. Colour-slot towers only.
    perception_weight: float = 0.0
    # perception.ColorListReadout: weight of the read-out loss at the colour list's
    # words (each piece's facts and expert status, from the language model); 0: off
    readout_weight: float = 0.0
    kinds: list[str] = field(default_factory=lambda: ["propose", "reflect"])  # example kinds trained on
    # a board-concepts tower's tokens made from each frame's true concepts
    # (perception.frame_concepts) instead of read ones: the language model learns to
    # plan from what is there to see, and a step costs the language model's time only
    teacher_concepts: bool = False
    # with teacher_concepts: the chance of each mistake a reader makes (a colour not in
    # the puzzle seen, a piece missed, a fact flipped; perception.corrupt_concepts), so
    # the model learns to plan through them; 0: the true concepts as they are
    concept_noise: float = 0.0
    tower_lr: float | None = None  # the vision tower's own learning rate (None: lr)

    def __post_init__(self) -> None:
        checks = [(self.lr > 0, f"lr must be > 0, got {self.lr}"),
                  (self.tower_lr is None or self.tower_lr >= 0,
                   f"tower_lr must be >= 0 (0: the tower stays as it is), got {self.tower_lr}"),
                  (self.epochs > 0, f"epochs must be > 0, got {self.epochs}"),
                  (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
                  (self.eval_every >= 0, f"eval_every must be >= 0 (0: at the end only), got {self.eval_every}")]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def fingerprint(self) -> str:
        """What a resume point must agree on (threads and checkpoint spacing may change)."""
        fields = {k: v for k, v in asdict(self).items() if k not in ("threads", "checkpoint_every", "eval_every")}
        return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class Example:
    prompt: str
    images: list[str]
    answer: str
    kind: str
    task: int
    acceptable: list[str]
    init_seed: int = -1
    t: int = -1
    root: str = ""  # the dataset directory (its episodes/ hold the perception labels)

    @property
    def colors(self) -> list[str]:
        match = _COLORS_IN_PROMPT.search(self.prompt)
        if not match:
            raise ValueError(f"no colour list in prompt: {self.prompt[-120:]!r}")
        return [c.strip() for c in match.group(1).split(",")]

    @property
    def plan(self) -> list[str]:
        """A reflect example's plan (its first action is what propose chose); [] for a propose example."""
        return plan_in_prompt(self.prompt) if self.kind == "reflect" else []


def load_examples(data_dirs: Sequence[str | Path]) -> list[Example]:
    """Examples of every ``llava.json`` given (a directory holding one, or the file)."""
    examples = []
    for item in data_dirs:
        path = Path(item)
        file = path / "llava.json" if path.is_dir() else path
        if not file.exists():
            raise FileNotFoundError(f"expected a LLaVA dataset at {file} (run `reflectvlm collect` first)")
        root = file.parent
        for row in json.loads(file.read_text()):
            human = next(c["value"] for c in row["conversations"] if c["from"] == "human")
            answer = next(c["value"] for c in row["conversations"] if c["from"] == "gpt")
            examples.append(
                Example(human, [str(root / p) for p in row["image"]], answer, row.get("kind", "propose"),
                        int(row.get("task", -1)), list(row.get("acceptable", [answer])),
                        int(row.get("init_seed", -1)), int(row.get("t", -1)), str(root))
            )
    return examples


def split_by_board(examples: list[Example], held_out_from: int) -> tuple[list[Example], list[Example]]:
    train = [e for e in examples if not is_held_out(e.task, held_out_from)]
    held = [e for e in examples if is_held_out(e.task, held_out_from)]
    return train, held


def training_sets(config: TrainConfig) -> tuple[list[Example], list[Example]]:
    """(training examples, held-out examples) of ``config.data``, the replay cap applied."""
    unknown = [d for d in config.replay_data if d not in config.data]
    if unknown:
        raise ValueError(f"replay_data must be a subset of data {config.data}; not in it: {unknown}")
    if config.replay_examples < 0:
        raise ValueError(f"replay_examples must be >= 0 (0: all), got {config.replay_examples}")
    replayed, rest = [], []
    for item in config.data:
        (replayed if item in config.replay_data else rest).extend(load_examples([item]))
    train_replayed, held_replayed = split_by_board(replayed, config.held_out_from)
    train_rest, held_rest = split_by_board(rest, config.held_out_from)
    if config.replay_examples and len(train_replayed) > config.replay_examples:
        train_replayed = random.Random(config.seed).sample(train_replayed, config.replay_examples)
    return train_replayed + train_rest, held_replayed + held_rest


def _image(path: str) -> Image.Image:
    with Image.open(path) as im:
        return im.convert("RGB")


class FrameCache:
    """Every frame read, resized and normalised by the processor once, then kept as
    uint8 (the processor's pixels are k/255 at the model's size, so exactly): a frame
    is seen by about three examples (goal and current of propose, plus reflect) and
    epochs repeat them, and decoding PNGs was a third of a training step."""

    def __init__(self, processor) -> None:
        self.processor = processor
        self.frames: dict[str, torch.Tensor] = {}
        self.tokens_per_image = _tokens_per_image(processor)
        self._uint8 = _processor_is_plain_rescale(processor)

    def pixels(self, paths: Sequence[str]) -> torch.Tensor:
        missing = [p for p in dict.fromkeys(paths) if p not in self.frames]
        if missing:
            fresh = self.processor.image_processor([_image(p) for p in missing], return_tensors="pt")["pixel_values"]
            for path, frame in zip(missing, fresh, strict=True):
                self.frames[path] = (frame * 255).round().to(torch.uint8) if self._uint8 else frame
        stacked = torch.stack([self.frames[p] for p in paths])
        return stacked.float() / 255 if self._uint8 else stacked


def _forced_concepts(tower, batch: list[Example], noise: float = 0.0, seed: int = 0, readings: Sequence[str] = ()):
    """The tower forced to every image's true concepts, in the batch's image order,
    corrupted with ``noise`` (seeded: a resumed run sees the same concepts); only the
    ``readings`` among them when some are named (the rest read)."""
    from .perception import corrupt_concepts, frame_concepts

    concepts = torch.stack([frame_concepts(p) for e in batch for p in e.images])
    if noise:
        concepts = corrupt_concepts(concepts, noise, torch.Generator().manual_seed(seed))
    return tower.forcing(concepts, readings)


def _tokens_per_image(processor) -> int:
    """How many placeholders the processor writes for one image of the model's size."""
    side = processor.image_processor.crop_size["height"]
    blank = Image.new("RGB", (side, side))
    image_token = processor.tokenizer.convert_tokens_to_ids(processor.image_token)
    ids = processor(text=[processor.image_token], images=[[blank]], return_tensors="pt")["input_ids"]
    return int((ids == image_token).sum())


def _processor_is_plain_rescale(processor) -> bool:
    """Pixels are k/255 (no mean/std normalisation): uint8 storage is exact."""
    ip = processor.image_processor
    return not getattr(ip, "do_normalize", True) or (
        list(ip.image_mean) == [0.0] * 3 and list(ip.image_std) == [1.0] * 3
    )


def collate(processor, batch: list[Example], frames: FrameCache | None = None) -> dict:
    """Right-padded inputs with labels on the answer tokens and end-of-sequence only.
    With ``frames`` the images come from that cache and the text is tokenised with its
    placeholders expanded as the processor expands them (the same tensors)."""
    tok = processor.tokenizer
    texts = [f"{e.prompt} {e.answer}" for e in batch]
    if frames is None:
        inputs = processor(text=texts, images=[[_image(p) for p in e.images] for e in batch], return_tensors="pt",
                           padding=True, padding_side="right")
    else:
        marker = processor.image_token
        expanded = [t.replace(marker, marker * frames.tokens_per_image) for t in texts]
        inputs = dict(tok(expanded, return_tensors="pt", padding=True, padding_side="right"))
        inputs["pixel_values"] = frames.pixels([p for e in batch for p in e.images])
    ids, mask = inputs["input_ids"], inputs["attention_mask"]
    lengths = mask.sum(dim=1)
    eos = torch.full((ids.shape[0], 1), tok.pad_token_id, dtype=ids.dtype)
    ids = torch.cat([ids, eos], dim=1)
    mask = torch.cat([mask, torch.zeros_like(eos)], dim=1)
    labels = torch.full_like(ids, -100)
    for row, example in enumerate(batch):
        n = len(tok(example.answer, add_special_tokens=False)["input_ids"])
        end = int(lengths[row])
        ids[row, end] = tok.eos_token_id
        mask[row, end] = 1
        labels[row, end - n : end + 1] = ids[row, end - n : end + 1]
    inputs["input_ids"], inputs["attention_mask"], inputs["labels"] = ids, mask, labels
    return inputs


SHARED_PREFIX_MIN_TOKENS = 8


def loss_sharing_prefix(model, inputs: dict, hidden: bool = False):
    """The answer loss of a right-padded batch, with the text every row starts with
    (the template's preamble up to the first image, about half of a propose prompt)
    run once and its keys/values repeated for the batch: the same loss and gradients
    as one forward over the whole batch, for about half the language model's work."""
    ids, mask = inputs["input_ids"], inputs["attention_mask"]
    image_id = model.config.image_token_id
    shared, first = 0, ids[0]
    while (shared < ids.shape[1] - 1 and int(first[shared]) != image_id
           and bool((ids[:, shared] == first[shared]).all()) and bool(mask[:, shared].all())):
        shared += 1
    if shared < SHARED_PREFIX_MIN_TOKENS:
        out = model(**inputs, output_hidden_states=hidden)
        return (out.loss, out.hidden_states[-1], 0) if hidden else out.loss
    out = model(input_ids=ids[:1, :shared], use_cache=True)
    cache = getattr(out, "cache", None) or out.past_key_values
    cache.batch_repeat_interleave(ids.shape[0])
    rest = dict(inputs)
    rest["input_ids"], rest["labels"] = ids[:, shared:], inputs["labels"][:, shared:]
    positions = torch.arange(shared, ids.shape[1]).unsqueeze(0).expand(ids.shape[0], -1)
    out = model(**rest, position_ids=positions, cache=cache, use_cache=True, output_hidden_states=hidden)
    return (out.loss, out.hidden_states[-1], shared) if hidden else out.loss


def build_model(config: TrainConfig):
    """The starting point: a checkpoint (full or LoRA) or a freshly built default."""
    if config.init:
        policy = VLMPolicy.load(config.init)
        model, processor = policy.model, policy.processor
    else:
        tokenizer = build_tokenizer()
        spec = TinyLlavaSpec(**config.spec)
        processor = build_processor(tokenizer, spec)
        model = build_tiny_model(spec, tokenizer, seed=config.seed)
    if config.lora:
        from peft import LoraConfig, get_peft_model

        lora = LoraConfig(r=config.lora_rank, lora_alpha=2 * config.lora_rank, lora_dropout=0.0,
                          target_modules=r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj)")
        model = get_peft_model(model, lora)
    return model, processor


def train(config: TrainConfig, progress: bool = True, stop: threading.Event | None = None,
          report_to: Sequence[str] = ()) -> dict:
    """Train, save the checkpoint and its ``training_record.json``; returns the record.
    Resume points go to ``OUT/resume`` every ``checkpoint_every`` steps, and a rerun
    with the same configuration continues from the last one, on the same data order.
    Once ``stop`` is set the current optimizer step finishes, a resume point is
    written and :class:`~services.common.resume.TrainingStopped` raised. Every step's
    loss and learning rates (``lm``, ``tower``) and the held-out metrics at the end go
    to ``OUT/metrics.jsonl`` and the reporters of ``report_to``
    (:mod:`services.common.training_log`)."""
    log = TrainingLog(config.out, "vlm", report_to)
    torch.set_num_threads(config.threads)
    torch.set_flush_denormal(True)  # denormal activations made elementwise ops ~3x slower on CPU
    torch.manual_seed(config.seed)
    train_set, held_out = training_sets(config)
    unknown_kinds = sorted(set(config.kinds) - {"propose", "reflect"})
    if unknown_kinds or not config.kinds:
        raise ValueError(f"kinds must be a non-empty subset of propose, reflect; got {config.kinds}")
    train_set = [e for e in train_set if e.kind in config.kinds]
    if config.max_examples:
        train_set = random.Random(config.seed).sample(train_set, min(config.max_examples, len(train_set)))
    if not train_set:
        raise ValueError(f"no training examples with task seed < {config.held_out_from} in {config.data}")
    model, processor = build_model(config)
    model.train()
    tower = _base_model(model).model.vision_tower
    if config.teacher_concepts and not getattr(tower.config, "concept_hidden", 0):
        raise ValueError("teacher_concepts needs a board-concepts tower (reflectvlm pretrain-concepts), "
                         f"this model has {type(tower).__name__}")
    if config.concept_noise and not config.teacher_concepts:
        raise ValueError(f"concept_noise {config.concept_noise} needs teacher_concepts (it corrupts the true concepts)")
    if not 0 <= config.concept_noise < 0.5:
        raise ValueError(f"concept_noise must be a probability in [0, 0.5), got {config.concept_noise}")
    if config.teacher_concepts and config.perception_weight:
        raise ValueError("teacher_concepts and perception_weight exclude each other: with forced concepts the "
                         "slot read-outs would read the true concepts back")
    perception = _perception(config, model)
    readout = _readout(config, model)
    if _tower_stays(config, tower, perception):
        tower.freeze()  # its tokens computed once per frame: the step costs the language model's time
    tower_ids = {id(p) for p in tower.parameters()}
    params = [p for p in model.parameters() if p.requires_grad]
    if perception is not None:
        params += list(perception[0].parameters())
    if readout is not None:
        params += list(readout.parameters())
    groups = [{"params": [p for p in params if id(p) not in tower_ids]},
              {"params": [p for p in params if id(p) in tower_ids],
               "lr": config.tower_lr if config.tower_lr is not None else config.lr}]
    group_names = [name for name, g in zip(("lm", "tower"), groups, strict=True) if g["params"]]
    groups = [g for g in groups if g["params"]]
    optimizer = torch.optim.AdamW(groups, lr=config.lr, weight_decay=config.weight_decay)
    steps_per_epoch = math.ceil(len(train_set) / config.batch_size)
    total = max(1, int(steps_per_epoch * config.epochs))
    warmup = max(1, int(config.warmup * total))

    def lr_at(step: int) -> float:
        if step < warmup:
            return (step + 1) / warmup
        return 0.5 * (1 + math.cos(math.pi * (step - warmup) / max(1, total - warmup)))

    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lr_at)
    out = Path(config.out)
    resume = out / RESUME_DIR
    heads = nn.ModuleDict({name: module for name, module in (
        ("tower", perception[0] if perception is not None else None), ("readout", readout)) if module is not None})
    first_step, losses, elapsed, rows = _load_progress(resume, config, model, optimizer, scheduler, heads)
    log.open(rows, total, asdict(config))
    batches = _batches(train_set, config.batch_size, config.seed)
    frames = FrameCache(processor)
    scored = [e for e in held_out if e.kind == "propose"]  # the periodic evaluations' and the final one's
    periodic = scored[:min(config.eval_examples, PERIODIC_EVAL_STATES)]
    for _ in range(first_step):  # replay the data order up to the resume point
        next(batches)
    session_started = time.time()
    if stop is not None and stop.is_set():  # before the first step: the point there is (if any) stays
        log.close()
        raise TrainingStopped(first_step, total, resume)
    bar = tqdm(range(first_step, total), desc="train-vlm", unit="step", disable=not progress,
               initial=first_step, total=total)
    for step in bar:
        batch = next(batches)
        inputs = collate(processor, batch, frames)
        labels = _state_labels(batch) if readout is not None or perception is not None else None
        forcing = (_forced_concepts(tower, batch, config.concept_noise, config.seed * 1_000_003 + step)
                   if config.teacher_concepts else nullcontext())
        with forcing:
            if readout is None:
                loss = loss_sharing_prefix(model, inputs)
            else:
                loss, hidden, offset = loss_sharing_prefix(model, inputs, hidden=True)
                extra = _readout_loss(readout, processor.tokenizer, inputs["input_ids"], hidden, offset, labels)
                if extra is not None:
                    loss = loss + config.readout_weight * extra
        if perception is not None:
            extra = _perception_loss(*perception, batch, labels)
            if extra is not None:
                loss = loss + config.perception_weight * extra
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        lrs = {name: g["lr"] for name, g in zip(group_names, optimizer.param_groups, strict=True)}
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(float(loss.detach()))
        log.step(step + 1, losses[-1], lrs)
        if config.eval_every and (step + 1) % config.eval_every == 0 and step + 1 < total:
            log.eval(step + 1, _periodic_eval(model, processor, periodic))
        if step % 10 == 0:
            bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
        stopping = stop is not None and stop.is_set()
        if stopping or (config.checkpoint_every and (step + 1) % config.checkpoint_every == 0 and step + 1 < total):
            _save_progress(resume, config, model, optimizer, scheduler, step + 1, losses,
                           elapsed + time.time() - session_started, heads, log.rows)
        if stopping:
            bar.close()
            log.close()
            if perception is not None:
                perception[1].close()
            raise TrainingStopped(step + 1, total, resume)
    bar.close()
    if perception is not None:
        perception[1].close()
    train_seconds = elapsed + time.time() - session_started

    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    if config.lora and config.init:
        model.save_pretrained(str(out))  # an adapter over the --init checkpoint it names
    else:
        if config.lora:
            model = model.merge_and_unload()  # the embedded default ships as one plain checkpoint
        VLMPolicy(model.eval(), processor, "training").save(out)
    policy = VLMPolicy.load(out)  # score what was saved (fp16 weights)
    metrics = evaluate_accuracy(policy, scored[: config.eval_examples])
    log.eval(total, metrics)
    log.close()
    record = {
        "config": asdict(config),
        "data": {"train_examples": len(train_set), "held_out_examples": len(held_out),
                 "held_out_boards": sorted({e.task for e in held_out})[:3] + ["..."],
                 "kinds": dict(Counter(e.kind for e in train_set))},
        "steps": total,
        "final_loss": float(np.mean(losses[-50:])),
        "train_seconds": round(train_seconds, 1),
        "held_out": metrics,
        "model_version": policy.model_version,
        **provenance(),  # git_commit, libraries, machine
        "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out / "training_record.json").write_text(json.dumps(record, indent=2) + "\n")
    remove_resume_point(resume)
    return record


def _tower_stays(config: TrainConfig, tower, perception) -> bool:
    """Whether nothing in this run changes or bypasses the tower's reading: its own
    learning rate 0 (or LoRA adapters on the language model only), no loss on its
    features, no teacher forcing."""
    unchanged = config.tower_lr == 0 or (config.lora and not any(p.requires_grad for p in tower.parameters()))
    return (unchanged and hasattr(tower, "freeze") and perception is None and not config.teacher_concepts)


RESUME_DIR = "resume"
PERIODIC_EVAL_STATES = 200  # held-out states scored every eval_every steps (the final evaluation: eval_examples)


def _periodic_eval(model, processor, examples: list[Example]) -> dict:
    """The model being trained scored on held-out propose ``examples`` (its training
    weights, not the fp16 copy saved at the end), then back in training mode. Nothing
    here draws random numbers, so the run's data order and weights are unchanged."""
    try:
        return evaluate_accuracy(VLMPolicy(model, processor, "training"), examples, progress=False)
    finally:
        model.train()


def _batches(train_set: list[Example], batch_size: int, seed: int):
    """Endless shuffled batches, the same sequence for the same seed (so a resumed
    run sees exactly the data the interrupted one would have)."""
    rng = random.Random(seed)
    order: list[Example] = []
    while True:
        if not order:
            order = train_set[:]
            rng.shuffle(order)
        batch, order = order[:batch_size], order[batch_size:]
        yield batch


def _perception(config: TrainConfig, model):
    """(heads, capture) when the perception loss is on, else None."""
    if config.perception_weight <= 0:
        return None
    from .perception import PerceptionHeads, TowerCapture
    from .vision import ColorSlotVisionModel

    tower = _base_model(model).model.vision_tower
    if not isinstance(tower, ColorSlotVisionModel):
        raise ValueError(f"perception_weight needs the colour-slot vision tower, this model has {type(tower).__name__}")
    torch.manual_seed(config.seed + 1)
    return PerceptionHeads(tower.config.hidden_size), TowerCapture(tower)


def _readout(config: TrainConfig, model):
    if config.readout_weight <= 0:
        return None
    from .perception import ColorListReadout

    torch.manual_seed(config.seed + 2)
    return ColorListReadout(_base_model(model).config.text_config.hidden_size)


def _base_model(model):
    """The LLaVA model under a peft wrapper, or the model itself."""
    return model.get_base_model() if hasattr(model, "get_base_model") else model


def _state_labels(batch: list[Example]) -> list:
    """Each example's perception labels (None where its episode records none)."""
    from .perception import state_labels

    return [state_labels(e.root, e.task, e.init_seed, e.t) if e.root and e.t >= 0 else None for e in batch]


def _readout_loss(readout, tokenizer, ids, hidden, offset: int, labels: list):
    """The colour-list read-out loss; ``hidden`` covers the tokens from ``offset`` on."""
    from .perception import color_list_positions

    positions = []
    for row in ids.tolist():
        found = color_list_positions(row, tokenizer)
        positions.append({c: i - offset for c, i in found.items() if i >= offset})
    return readout.loss(hidden, positions, labels)


def _perception_loss(heads, capture, batch: list[Example], labels: list):
    """The read-out loss on the goal and current frames of every labelled example
    (the tower ran on the batch's images in prompt order)."""
    tokens = capture.tokens
    first = np.cumsum([0] + [len(e.images) for e in batch])[:-1]
    return heads.loss(tokens[first], tokens[first + 1], labels)


def _save_progress(resume: Path, config: TrainConfig, model, optimizer, scheduler, step: int,
                   losses: list[float], elapsed: float, heads=None, metrics_rows: int = 0) -> None:
    """Weights and optimizer moments as safetensors, the rest as JSON (with the rows
    of ``OUT/metrics.jsonl`` written so far)."""
    tensors = {f"model.{k}": v.detach().contiguous() for k, v in model.state_dict().items()}
    if heads is not None:
        tensors.update({f"perception.{k}": v.detach().contiguous() for k, v in heads.state_dict().items()})
    moments, param_groups = optimizer_tensors(optimizer)
    write_resume_point(resume, {**tensors, **moments},
                       {"fingerprint": config.fingerprint(), "step": step, "losses": losses, "elapsed_s": elapsed,
                        "param_groups": param_groups, "scheduler": scheduler.state_dict(), ROWS_KEY: metrics_rows})


def _load_progress(resume: Path, config: TrainConfig, model, optimizer, scheduler, heads=None
                   ) -> tuple[int, list[float], float, int]:
    """(first step, losses so far, seconds trained so far, rows of ``OUT/metrics.jsonl``
    before the point); (0, [], 0, 0) when there is no resume point. A point written for
    another configuration is refused."""
    point = read_resume_point(resume, config.fingerprint())
    if point is None:
        return 0, [], 0.0, 0
    meta, tensors = point
    model.load_state_dict({k[len("model."):]: v for k, v in tensors.items() if k.startswith("model.")})
    if heads is not None:
        heads.load_state_dict({k[len("perception."):]: v for k, v in tensors.items() if k.startswith("perception.")})
    restore_optimizer(optimizer, tensors, meta["param_groups"])
    scheduler.load_state_dict(meta["scheduler"])
    return int(meta["step"]), list(meta["losses"]), float(meta["elapsed_s"]), int(meta.get(ROWS_KEY, 0))


class _AccuracyTally:
    """Right and exact counts by the expert's verb, and the pick-up states by regime
    with what was picked when wrong: one set of states' part of eval-vlm's figures."""

    def __init__(self) -> None:
        self.right, self.exact, self.totals = Counter(), Counter(), Counter()
        self.regimes: dict[str, Counter] = {}

    def add(self, verb: str, right: bool, exact: bool, regime: str | None = None, wrong_pick: str = "") -> None:
        self.totals[verb] += 1
        self.right[verb] += right
        self.exact[verb] += exact
        if regime is not None:
            counts = self.regimes.setdefault(regime, Counter())
            counts["states"] += 1
            counts["right" if right else wrong_pick] += 1

    def summary(self) -> dict:
        n = sum(self.totals.values())
        return {
            "states": n,
            "accuracy": sum(self.right.values()) / max(1, n),
            "exact_match": sum(self.exact.values()) / max(1, n),
            "by_verb": {v: {"states": self.totals[v], "accuracy": self.right[v] / self.totals[v],
                            "exact_match": self.exact[v] / self.totals[v]} for v in sorted(self.totals)},
            "pick_up_by_regime": {
                regime: {"states": c["states"], "accuracy": c["right"] / c["states"],
                         "wrong_picks": {k: v for k, v in c.most_common() if k not in ("states", "right")}}
                for regime, c in sorted(self.regimes.items())},
        }


def evaluate_accuracy(policy: VLMPolicy, examples: list[Example], batch_size: int = 8,
                      progress: bool = True, true_concepts: bool = False, true_readings: Sequence[str] = (),
                      split_at: int | None = None) -> dict:
    """A proposal is right when it is in the expert's acceptable set; exact match is
    beside it; both broken down by the expert's verb. Where the states carry their
    labels, the pick-up states also by regime (``perception.pick_up_regime``) with what
    was picked when wrong (the picked piece's expert status, or the other verb).
    ``true_concepts``: a board-concepts tower sees each frame's true concepts instead
    of reading them (what the policy plans given perfect perception); ``true_readings``
    (vision.ORACLE_READINGS): only these true, the rest read (what each reader costs).
    ``split_at``: also the figures of the first ``split_at`` examples and of the rest
    (``parts``), so one pass scores a protocol's prefix and the states after it."""
    from .perception import pick_up_regime, state_labels

    tower = _base_model(policy.model).model.vision_tower
    if (true_concepts or true_readings) and not getattr(tower.config, "concept_hidden", 0):
        raise ValueError(f"true_concepts needs a board-concepts tower, this model has {type(tower).__name__}")
    if true_concepts and true_readings:
        raise ValueError(f"true_concepts takes every reading: true_readings {list(true_readings)} would narrow it")

    if split_at is not None and not 0 < split_at < len(examples):
        raise ValueError(f"split_at must leave states on both sides, between 1 and {len(examples) - 1}: "
                         f"got {split_at} for {len(examples)} states")
    forced = true_concepts or true_readings
    tally = _AccuracyTally()
    parts = {} if split_at is None else {f"first_{split_at}": _AccuracyTally(), f"after_{split_at}": _AccuracyTally()}
    first_part, rest_part = parts.values() if parts else (None, None)
    revision = Counter()  # reflect examples: the plan's first action against the reflected one
    plans_by_state: dict[tuple, tuple[list[str], list]] = {}  # reflect examples of one state: its judged plans
    bar = tqdm(range(0, len(examples), batch_size), desc="eval", unit="batch", disable=not progress)
    for start in bar:
        chunk = examples[start : start + batch_size]
        requests = [ScoreRequest(e.prompt, [np.asarray(_image(p)) for p in e.images], candidates_for(e.colors))
                    for e in chunk]
        with _forced_concepts(tower, chunk, readings=true_readings) if forced else nullcontext():
            scores = policy.score(requests)
        for index, (example, ranked) in enumerate(zip(chunk, scores, strict=True), start):
            best = ranked[0][0]
            verb = parse_action(example.answer).verb
            if example.plan:
                scored = dict(ranked)
                margin = ranked[0][1] - scored.get(example.plan[0], float("-inf"))
                count_revision(revision, example.plan[0], best, example.acceptable, margin)
                key = (example.root, example.task, example.init_seed, example.t)
                plans_by_state.setdefault(key, (example.acceptable, []))[1].append((example.plan[0], scored))
            label = state_labels(example.root, example.task, example.init_seed, example.t) \
                if verb == "pick up" and example.root else None
            outcome = dict(verb=verb, right=best in example.acceptable, exact=best == example.answer)
            if label is not None:
                chosen = parse_action(best)
                outcome.update(regime=pick_up_regime(label), wrong_pick=label.status.get(chosen.color, "?")
                               if chosen.verb == "pick up" else chosen.verb)
            tally.add(**outcome)
            if parts:
                (first_part if index < split_at else rest_part).add(**outcome)
    return {
        **tally.summary(),
        **({"parts": {name: part.summary() for name, part in parts.items()}} if parts else {}),
        **({"reflection": revision_summary(revision)} if revision else {}),
        **({"plan_choice": plan_choice_summary(list(plans_by_state.values()))} if plans_by_state else {}),
    }


def plan_choice_summary(states: list[tuple[list[str], list]]) -> dict:
    """Each rule of :mod:`services.common.plan_choice` over the states whose several plans
    were reflected on (a collected set's K candidates, in rank order): how often the
    action it takes is right; beside them, how often one of the plans' first actions is
    (what a rule that picks among them could reach)."""
    return {"states": len(states), "plans_per_state": sum(len(j) for _, j in states) / len(states),
            "some_first_right": sum(any(f in acceptable for f, _ in judged) for acceptable, judged in states)
            / len(states),
            "accuracy": {rule: sum(choose(rule, judged) in acceptable for acceptable, judged in states) / len(states)
                         for rule in PLAN_CHOICES}}


# log-probability margins (nats) a revision would have to clear over the plan's first action
REVISION_MARGINS = (0.5, 1.0, 2.0, 4.0)


def count_revision(counts: Counter, proposed: str, reflected: str, acceptable: Sequence[str],
                   margin: float | None = None) -> None:
    """One reflect example: was the plan's first action (the proposal) right, was it revised, and how.
    ``margin`` (the reflected action's log-probability above the proposal's, under the
    reflect prompt): also whether the action is right when a revision must clear each of
    ``REVISION_MARGINS``, the proposal kept otherwise (what a gated reflection would do)."""
    proposed_right, reflected_right = proposed in acceptable, reflected in acceptable
    counts["states"] += 1
    counts["proposed_right"] += proposed_right
    if reflected != proposed:
        counts["revised"] += 1
        counts["fixed" if reflected_right and not proposed_right else
               "broken" if proposed_right and not reflected_right else "wrong_to_wrong"] += 1
    if margin is not None:
        counts["gated_states"] += 1
        for threshold in REVISION_MARGINS:
            revise = reflected != proposed and margin > threshold
            counts[f"gated_right_{threshold}"] += reflected_right if revise else proposed_right


def revision_summary(counts: Counter) -> dict:
    """What reflection did on these states: the proposals' accuracy beside the reflected
    actions' (``accuracy`` above), how often it revised, and revisions by outcome; where
    the margins were counted, the accuracy of a revision gated by each margin."""
    n = counts["states"]
    summary = {"states": n, "proposed_accuracy": counts["proposed_right"] / n, "revised": counts["revised"] / n,
               "fixed": counts["fixed"], "broken": counts["broken"], "wrong_to_wrong": counts["wrong_to_wrong"]}
    if counts["gated_states"]:
        summary["gated_accuracy"] = {str(m): counts[f"gated_right_{m}"] / counts["gated_states"]
                                     for m in REVISION_MARGINS}
    return summary


