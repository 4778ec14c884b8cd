"""The vision tower's height reader, trained on rendered goals (issue 17).

On every pair of pieces that are related at all, the one whose top is lower in the
goal must go in first, and the lowest piece not yet in can always go in
(``tests/sim_worker/test_generator.py``). So one number per colour, read off the goal
frame, orders the goal. :class:`vision.HeightReader` reads it from the board's
window and the colour's mask; here it is trained alone on the goals of many boards
(``reflectvlm render-goals``: no rollouts, about 0.2 s a board), with the tower's
pixel classifier frozen for the masks, and scored on held-out boards by what the
planner needs: how often the predicted tops order a related pair the goal's way.

The result is a plain VLM checkpoint whose tower reads the tops (a tower without a
reader is first grown into ``board-heights``; the language model does not use the
new features until ``train-vlm`` moves their weights).
"""

from __future__ import annotations

import hashlib
import json
import math
import random
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.common.actions import COLORS
from services.common.resume import (
    TrainingStopped,
    optimizer_tensors,
    read_resume_point,
    restore_optimizer,
    write_resume_point,
)
from services.common.training_log import ROWS_KEY, TrainingLog
from services.sim_worker.assembly.tasksets import HELD_OUT_FROM, is_held_out
from services.sim_worker.goal_renders import load_goal_shards

from .perception import goal_tops, must_precede
from .vision import TOP_SCALE, ColorSlotVisionModel, lacks_concepts


@dataclass
class HeightPretraining:
    goals: list[str]  # render-goals directories of training boards
    held_out_goals: list[str]  # of held-out boards, scored after every epoch
    epochs: int = 8
    batch_size: int = 64  # (goal frame, colour) cases per step
    lr: float = 2e-3
    max_goals: int | None = None  # training goal frames used (all when None)
    held_out_from: int = HELD_OUT_FROM
    seed: int = 0

    def fingerprint(self) -> str:
        return reader_fingerprint(self)


def reader_fingerprint(settings) -> str:
    """What a reader's resume point must agree on: every setting (a dataclass) but
    ``epochs`` (the learning rate is constant, so a finished run asked for more epochs
    goes on from its last)."""
    fields = {k: v for k, v in asdict(settings).items() if k != "epochs"}
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class GoalCases:
    """Goal frames as the reader sees them, kept as uint8, and one case per colour on
    the board that the tower would read (present in the window)."""

    windows: torch.Tensor  # [N, 3, h, w] uint8: the board's window
    masks: torch.Tensor  # [N, len(COLORS), h, w] uint8: soft colour masks x 255
    seeds: list[int]  # board seed per frame
    cases: torch.Tensor  # [M, 2] long: (frame, colour index)
    tops: torch.Tensor  # [M] float: the colour's top in the goal, voxels
    skipped: int = 0  # colours on a board but too hidden in its window to be read

    def inputs(self, rows: torch.Tensor, flip: bool = False) -> torch.Tensor:
        frames, colors = self.cases[rows, 0], self.cases[rows, 1]
        x = torch.cat([self.windows[frames], self.masks[frames, colors][:, None]], 1).float() / 255
        return x.flip(-1) if flip else x


def goal_cases(tower: ColorSlotVisionModel, processor, dirs: list[str], held_out_from: int, held_out: bool,
               limit: int | None = None, batch: int = 64) -> GoalCases:
    """Read the goal shards under ``dirs`` (only held-out boards when ``held_out``, only
    training boards otherwise: a shard of the other kind is an error)."""
    windows, masks, seeds, cases, tops = [], [], [], [], []
    skipped = 0
    pending: list[tuple[int, np.ndarray]] = []

    def flush() -> None:
        nonlocal skipped
        pixels = processor.image_processor([image for _, image in pending], return_tensors="pt")["pixel_values"]
        with torch.no_grad():
            window, board = tower.board_masks(pixels.float())
        present = tower.present_colors(board)
        board = board[:, : len(COLORS)]
        for k, (seed, _) in enumerate(pending):
            frame = len(seeds)
            seeds.append(seed)
            for color, top in goal_tops(seed).items():
                c = COLORS.index(color)
                if present[k, c]:
                    cases.append((frame, c))
                    tops.append(float(top))
                else:
                    skipped += 1
        windows.append((window * 255).round().to(torch.uint8))
        masks.append((board * 255).round().to(torch.uint8))
        pending.clear()

    for seed, _init_seed, image in load_goal_shards(dirs):
        if is_held_out(seed, held_out_from) != held_out:
            kind = "held-out" if held_out else "training"
            raise ValueError(f"goal shards under {dirs} hold board {seed}, which is not a {kind} board "
                             f"(held out: boards {held_out_from}-999 and the evaluation range)")
        pending.append((seed, image))
        if len(pending) == batch:
            flush()
        if limit is not None and len(seeds) + len(pending) >= limit:
            break
    if pending:
        flush()
    if not seeds:
        raise ValueError(f"no goal frames under {dirs}")
    return GoalCases(torch.cat(windows), torch.cat(masks), seeds, torch.tensor(cases, dtype=torch.long),
                     torch.tensor(tops), skipped)


def order_of_tops(guesses: Sequence[dict[str, float]], seeds: Sequence[int]) -> dict:
    """How predicted tops (per frame, colour -> voxels; frame k is of board
    ``seeds[k]``) order each frame's pairs of colours that have a guess: on the related
    pairs (where the lower top goes first), and must-precede overall when relatedness
    is known."""
    return order_of_guesses(guesses, [must_precede(seed) for seed in seeds])


def order_of_guesses(guesses: Sequence[dict[str, float]], befores: Sequence[dict[tuple[str, str], bool]]) -> dict:
    """:func:`order_of_tops` with each frame's must-precede table given (``befores[k]``,
    as :func:`perception.must_precede` makes it)."""
    right = related = full = pairs = 0
    for tops, before in zip(guesses, befores, strict=True):
        for (a, b), value in before.items():
            if a not in tops or b not in tops:
                continue
            is_related = value or before[(b, a)]
            lower = tops[a] < tops[b]
            pairs += 1
            full += (is_related and lower) == value
            if is_related:
                related += 1
                right += lower == value
    return {"order_on_related_pairs": round(right / max(1, related), 4), "related_pairs": related,
            "precedes_given_relatedness": round(full / max(1, pairs), 4), "pairs": pairs}


def order_scores(predicted: torch.Tensor, data: GoalCases) -> dict:
    """:func:`order_of_tops` of the predicted tops (one per case), with the mean error
    in voxels."""
    guesses: list[dict[str, float]] = [{} for _ in data.seeds]
    for (frame, c), value in zip(data.cases.tolist(), predicted.tolist(), strict=True):
        guesses[frame][COLORS[c]] = value
    kept = [k for k, guess in enumerate(guesses) if guess]
    error = float((predicted - data.tops).abs().mean())
    return {**order_of_tops([guesses[k] for k in kept], [data.seeds[k] for k in kept]),
            "top_error_voxels": round(error, 3), "cases": len(data.tops), "hidden_colours": data.skipped}


def predict_cases(reader: nn.Module, inputs, cases: int, batch: int = 256) -> torch.Tensor:
    """A reader's outputs on all ``cases`` (``inputs(rows)`` makes a batch of them), in
    eval mode and without gradients."""
    reader.eval()
    with torch.no_grad():
        return torch.cat([reader(inputs(torch.arange(i, min(i + batch, cases)))) for i in range(0, cases, batch)])


def train_height_reader(tower: ColorSlotVisionModel, processor, settings: HeightPretraining,
                        resume: Path | None = None, progress: bool = True, stop: threading.Event | None = None,
                        log: TrainingLog | None = None) -> dict:
    """Train ``tower.height_reader`` in place; held-out order after every epoch. With
    ``resume``, a point is written after every epoch and a run started again goes on
    from the last one. ``log``: the curves (:func:`train_reader_epochs`)."""
    if not tower.config.height_channels:
        raise ValueError("this tower has no height reader (height_channels 0): grow it into board-heights first")
    started = time.time()
    train = goal_cases(tower, processor, settings.goals, settings.held_out_from, False, settings.max_goals)
    scored = goal_cases(tower, processor, settings.held_out_goals, settings.held_out_from, True)
    if progress:
        print(f"heights: {len(train.seeds)} training goals ({len(train.tops)} cases), {len(scored.seeds)} held-out "
              f"({len(scored.tops)} cases), read in {time.time() - started:.0f} s", flush=True)
    reader = tower.height_reader
    history, elapsed = train_reader_epochs(
        reader, settings, len(train.tops), resume, progress, "heights",
        lambda rows, flip: nn.functional.smooth_l1_loss(reader(train.inputs(rows, flip)) / TOP_SCALE,
                                                        train.tops[rows] / TOP_SCALE),
        lambda: order_scores(predict_cases(reader, scored.inputs, len(scored.tops)), scored), stop, log)
    reader.eval()
    return {"train_goals": len(train.seeds), "train_cases": len(train.tops), "held_out_goals": len(scored.seeds),
            "history": history, "final": history[-1] if history else None,
            "train_seconds": round(elapsed, 1)}


def train_reader_epochs(reader: nn.Module, settings, cases: int, resume: Path | None, progress: bool, name: str,
                        batch_loss, held_out_scores, stop: threading.Event | None = None,
                        log: TrainingLog | None = None) -> tuple[list[dict], float]:
    """The readers' shared loop: AdamW at a constant ``settings.lr`` over ``cases``
    training cases in seeded random batches of ``settings.batch_size`` (each batch
    mirrored or not at random), ``batch_loss(rows, flip)`` per batch,
    ``held_out_scores()`` after every epoch. With ``resume``, a point (the reader and
    its optimizer) is written after every epoch and a run started again goes on from
    the last one. Once ``stop`` is set the current step finishes, a point is written
    (mid-epoch: the batches done of it) and :class:`TrainingStopped` raised. Leaves the
    reader in eval mode; returns (history, seconds). ``log`` (opened here, where the
    run starts) gets every step's loss and each epoch's held-out scores; steps count on
    across the epochs."""
    optimizer = torch.optim.AdamW(reader.parameters(), settings.lr, weight_decay=1e-2)
    first, history, elapsed = 0, [], 0.0
    first_batch, first_losses = 0, []  # a point written mid-epoch: the batches done of epoch ``first``
    point = read_resume_point(resume, settings.fingerprint()) if resume is not None else None
    if point is not None:
        meta, tensors = point
        reader.load_state_dict({k[len("reader."):]: v for k, v in tensors.items() if k.startswith("reader.")})
        restore_optimizer(optimizer, tensors, meta["param_groups"])
        first, history, elapsed = int(meta["epoch"]), meta["history"], float(meta["elapsed_s"])
        first_batch, first_losses = int(meta.get("batch", 0)), list(meta.get("losses", []))
    per_epoch = math.ceil(cases / settings.batch_size)
    total = per_epoch * settings.epochs
    log = log or TrainingLog(None, name)
    log.open(int(point[0].get(ROWS_KEY, 0)) if point is not None else 0, total, asdict(settings))

    def save(epoch: int, batch: int = 0, losses: Sequence[float] = ()) -> None:
        moments, groups = optimizer_tensors(optimizer)
        tensors = {f"reader.{k}": v.detach().contiguous() for k, v in reader.state_dict().items()}
        write_resume_point(resume, {**tensors, **moments},
                           {"fingerprint": settings.fingerprint(), "epoch": epoch, "batch": batch,
                            "losses": list(losses), "history": history, "elapsed_s": elapsed, "param_groups": groups,
                            ROWS_KEY: log.rows})

    def stopped(step: int) -> TrainingStopped:
        log.close()
        return TrainingStopped(step, total, resume)

    if stop is not None and stop.is_set():
        raise stopped(first * per_epoch + first_batch)
    for epoch in range(first, settings.epochs):
        epoch_started = time.time()
        epoch_seed = settings.seed * 1000 + epoch  # the same batches after a resume
        flips = random.Random(epoch_seed)
        order = torch.randperm(cases, generator=torch.Generator().manual_seed(epoch_seed))
        reader.train()
        losses = first_losses if epoch == first else []
        for batch, start in enumerate(range(0, len(order), settings.batch_size)):
            flip = flips.random() < 0.5
            if epoch == first and batch < first_batch:
                continue  # done before the stop
            loss = batch_loss(order[start:start + settings.batch_size], flip)
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
            log.step(epoch * per_epoch + batch + 1, losses[-1], settings.lr, epoch=epoch + 1)
            if stop is not None and stop.is_set():
                elapsed += time.time() - epoch_started
                if resume is not None:
                    save(epoch, batch + 1, losses)
                reader.eval()
                raise stopped(epoch * per_epoch + batch + 1)
        elapsed += time.time() - epoch_started
        scores = held_out_scores()
        record = {"epoch": epoch + 1, "train_loss": round(float(np.mean(losses)), 5), **scores,
                  "elapsed_s": round(elapsed, 1)}
        history.append(record)
        log.eval((epoch + 1) * per_epoch, scores, epoch=epoch + 1)
        if progress:
            print(f"{name} epoch {epoch + 1}: {json.dumps(record)}", flush=True)
        if resume is not None:
            save(epoch + 1)
    reader.eval()
    log.close()
    return history, elapsed


def pretrain_concepts_reader_checkpoint(settings, out: str | Path, init: str, name: str, reader: str,
                                        fit_reader, train, progress: bool = True,
                                        stop: threading.Event | None = None, report_to: Sequence[str] = ()) -> dict:
    """The commands that train one reader of a board-concepts tower on collected frames
    (pretrain-upright, pretrain-placed-tops): load ``init``, refuse a tower without
    concepts (``reader`` names what is missing), ``fit_reader(tower)`` gives the tower
    the reader ``settings`` ask for and returns whether it grew one, ``train(tower,
    processor, settings, resume, progress, stop, log)`` trains it; the checkpoint is
    saved to ``out`` with ``{name}_record.json`` beside it. Resumable: each epoch's
    point is kept under ``out/resume``; the curves go to ``out/metrics.jsonl`` and the
    reporters of ``report_to``."""
    from services.common.provenance import provenance

    from .model import VLMPolicy

    policy = VLMPolicy.load(init)
    model, processor = policy.model, policy.processor
    tower = model.model.vision_tower
    if lacks_concepts(tower):
        raise ValueError(f"the {reader} is part of a board-concepts tower, {init} has {lacks_concepts(tower)}")
    grown = fit_reader(tower)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = train(tower.eval(), processor, settings, out / "resume", progress, stop,
                   TrainingLog(out, name, report_to))
    tower.clear_token_cache()
    VLMPolicy(model.eval(), processor, "pretraining").save(out)
    record = {"settings": {**asdict(settings), "init": init, "grown": grown}, **report, **provenance(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / f"{name}_record.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


def pretrain_heights_checkpoint(settings: HeightPretraining, out: str | Path, init: str, progress: bool = True,
                                stop: threading.Event | None = None, report_to: Sequence[str] = ()) -> dict:
    """Load ``init`` (a colour-slot VLM checkpoint; a tower without a height reader is
    grown into ``board-heights``, its reader started afresh), train the reader, save
    the checkpoint to ``out`` with ``heights_record.json`` beside it. Resumable: each
    epoch's point is kept under ``out/resume`` (the reader and its optimizer, under a
    megabyte), so a stopped run, or a finished one given more ``epochs``, goes on; the
    curves go to ``out/metrics.jsonl`` and the reporters of ``report_to``."""
    from services.common.provenance import provenance

    from .model import TinyLlavaSpec, VLMPolicy, grow_vision_tower

    policy = VLMPolicy.load(init)
    model, processor = policy.model, policy.processor
    tower = model.model.vision_tower
    if not isinstance(tower, ColorSlotVisionModel):
        raise ValueError(f"the height reader needs a colour-slot vision tower, {init} has {type(tower).__name__}")
    grown = not tower.config.height_channels
    if grown:
        c = tower.config
        spec = TinyLlavaSpec(vision="board-heights", image_size=c.image_size, vision_hidden=c.hidden_size,
                             vision_layers=c.num_hidden_layers, vision_heads=c.num_attention_heads)
        model, processor = grow_vision_tower(model, processor, spec)
        tower = model.model.vision_tower
        torch.manual_seed(settings.seed)
        tower.height_reader.restart()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    report = train_height_reader(tower, processor, settings, out / "resume", progress, stop,
                                 TrainingLog(out, "heights", report_to))
    tower.clear_token_cache()
    VLMPolicy(model.eval(), processor, "pretraining").save(out)
    record = {"settings": {**asdict(settings), "init": init, "grown": grown}, **report, **provenance(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "heights_record.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
