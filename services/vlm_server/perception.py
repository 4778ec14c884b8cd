"""Perception supervision and probes for the colour-slot vision tower.

The simulator knows what a camera only shows: per piece whether it is in the board,
held, upright, and from the generator which piece must go in before which. Collected
episodes record those facts per step (``piece_facts``), so they can

- **supervise** the tower while the VLM trains (``TrainConfig.perception_weight``:
  small heads on the tower's slot tokens, used in training only; the checkpoint stays
  a plain LLaVA directory), and
- **probe** it afterwards (:func:`probe_perception`): linear read-outs fitted on the
  frozen tokens of training boards, scored on held-out boards, which separates "can
  it see" from "can it plan".

Slot ``k`` of an image is the palette colour ``COLORS[k]`` (vision.py).
"""

from __future__ import annotations

import json
import random
from collections import Counter
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.common.actions import COLORS
from services.common.training_log import TrainingLog
from services.sim_worker.assembly.expert import PIECE_STATUSES
from services.sim_worker.assembly.generator import generate_board
from services.sim_worker.assembly.tasksets import HELD_OUT_FROM, is_held_out

FACTS = ("at_goal", "held", "upright")
HEIGHT_SCALE = 4.0  # voxels: goal tops are regressed in these units (about their spread)


@lru_cache(maxsize=4096)
def _episode(path: str) -> dict:
    return json.loads(Path(path).read_text())


@lru_cache(maxsize=4096)
def must_precede(seed: int, min_pieces: int = 2, max_pieces: int = 8) -> dict[tuple[str, str], bool]:
    """For every ordered pair of the board's colours: must the first go in before the
    second (the transitive closure of the generator's dependency edges)?"""
    board = generate_board(seed, min_pieces=min_pieces, max_pieces=max_pieces)
    colors = [p.color for p in board.pieces]
    n = len(colors)
    before = np.zeros((n, n), dtype=bool)
    for p, q in board.edges:
        before[p, q] = True
    for k in range(n):  # Floyd-Warshall closure
        before |= before[:, [k]] & before[[k], :]
    return {(colors[a], colors[b]): bool(before[a, b]) for a in range(n) for b in range(n) if a != b}


@lru_cache(maxsize=4096)
def goal_tops(seed: int, min_pieces: int = 2, max_pieces: int = 8) -> dict[str, int]:
    """Each colour's top above the base plate in the goal, in voxels. On every pair of
    pieces one must precede, the one with the lower top goes first
    (``tests/sim_worker/test_generator.py``): one number per colour orders the goal."""
    board = generate_board(seed, min_pieces=min_pieces, max_pieces=max_pieces)
    return {p.color: p.bbox_hi[2] - board.base_height for p in board.pieces}


@dataclass(frozen=True)
class StateLabels:
    """What is true in one collected state (frame t of an episode)."""

    colors: list[str]
    facts: dict[str, dict[str, bool]]  # colour -> FACTS
    precedes: dict[tuple[str, str], bool]
    status: dict[str, str]  # colour -> the expert's piece status (expert.PIECE_STATUSES)
    tops: dict[str, int]  # colour -> its top in the goal (goal_tops)


def state_labels(root: str | Path, task: int, init_seed: int, t: int) -> StateLabels | None:
    """The labels of step ``t`` of episode (task, init_seed) under ``root``; None when the
    record has no ``piece_facts`` (collected before they were recorded)."""
    path = Path(root) / "episodes" / f"{task}_{init_seed}.json"
    if not path.exists():
        return None
    record = _episode(str(path))
    steps = record["steps"]
    if t >= len(steps) or "piece_facts" not in steps[t]:
        return None
    spec = record["task"]
    board = (int(spec["seed"]), int(spec.get("min_pieces", 2)), int(spec.get("max_pieces", 8)))
    return StateLabels(list(record["colors"]), steps[t]["piece_facts"], must_precede(*board),
                       dict(steps[t].get("piece_status", {})), goal_tops(*board))


def pick_up_regime(label: StateLabels) -> str:
    """Which choice a pick-up state asks for (Algorithm 3): "build" when some piece can go
    in (READY, or BAD_D: on its side), "remove" when none can and a piece sitting in
    the board before its predecessor has to come out first."""
    return "build" if any(label.status.get(c) in ("READY", "BAD_D") for c in label.colors) else "remove"


class PerceptionHeads(nn.Module):
    """Read-outs from slot tokens: the current frame's facts per colour, and from the
    goal frame's tokens which colour must precede which (bilinear) and each colour's
    top in the goal (linear, in units of HEIGHT_SCALE)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.facts = nn.Linear(hidden, len(FACTS))
        self.first = nn.Linear(hidden, hidden)
        self.second = nn.Linear(hidden, hidden)
        self.height = nn.Linear(hidden, 1)

    def predict(self, goal_tokens: torch.Tensor, current_tokens: torch.Tensor, slots: list[int]
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """For one state's ``slots`` ([D] tokens of one image each, [T, D]): fact logits
        [n, len(FACTS)] from the current frame, must-precede logits [n, n] (row before
        column) and goal tops [n] (voxels / HEIGHT_SCALE) from the goal frame."""
        goal = goal_tokens[slots]
        first, second = self.first(goal), self.second(goal)
        return self.facts(current_tokens[slots]), first @ second.T / first.shape[-1] ** 0.5, self.height(goal)[:, 0]

    def loss(self, goal_tokens: torch.Tensor, current_tokens: torch.Tensor, labels: Sequence[StateLabels | None]
             ) -> torch.Tensor | None:
        """Mean binary cross-entropy over every labelled (colour, fact) and ordered pair,
        plus the smooth L1 error of the goal tops; None when nothing in the batch is
        labelled."""
        fact_logits, fact_targets, pair_logits, pair_targets, heights, tops = [], [], [], [], [], []
        for b, label in enumerate(labels):
            if label is None:
                continue
            slots = [COLORS.index(c) for c in label.colors]
            facts, scores, height = self.predict(goal_tokens[b], current_tokens[b], slots)
            heights.append(height)
            tops.append(torch.tensor([label.tops[c] / HEIGHT_SCALE for c in label.colors]))
            fact_logits.append(facts)
            fact_targets.append(torch.tensor([[float(label.facts[c][f]) for f in FACTS] for c in label.colors]))
            n = len(slots)
            off_diagonal = ~torch.eye(n, dtype=torch.bool)
            pair_logits.append(scores[off_diagonal])
            pair_targets.append(torch.tensor([[float(label.precedes.get((label.colors[i], label.colors[j]), False))
                                               for j in range(n)] for i in range(n)])[off_diagonal])
        if not fact_logits:
            return None
        bce = nn.functional.binary_cross_entropy_with_logits
        facts = bce(torch.cat(fact_logits), torch.cat(fact_targets).to(fact_logits[0].dtype))
        pairs = bce(torch.cat(pair_logits), torch.cat(pair_targets).to(pair_logits[0].dtype))
        height = nn.functional.smooth_l1_loss(torch.cat(heights), torch.cat(tops).to(heights[0].dtype))
        return facts + pairs + height


class ColorListReadout(nn.Module):
    """Read-outs from the language model's hidden state at each colour of the prompt's
    colour list: that piece's facts, its expert status and its top in the goal. The
    answer has to name one of these colours, so teaching each colour word to gather
    its own piece's state from the image tokens gives the model dense supervision for
    exactly the binding (colour word <-> image slot) the answer needs; the top is
    the goal frame's share of it (which piece is lowest among those still out decides
    the pick-up, docs/vlm.md run 8). Used in training only."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.out = nn.Linear(hidden, len(FACTS) + len(PIECE_STATUSES) + 1)

    def loss(self, hidden: torch.Tensor, positions: list[dict[str, int]], labels: Sequence[StateLabels | None]
             ) -> torch.Tensor | None:
        """``hidden`` [B, T, D]; ``positions[b]`` maps each colour of row b to its token
        index in the colour list."""
        logits, facts, statuses, tops = [], [], [], []
        for b, label in enumerate(labels):
            if label is None or not positions[b] or not label.status:
                continue
            colors = [c for c in label.colors if c in positions[b]]
            logits.append(self.out(hidden[b, [positions[b][c] for c in colors]]))
            facts.append(torch.tensor([[float(label.facts[c][f]) for f in FACTS] for c in colors]))
            statuses.append(torch.tensor([PIECE_STATUSES.index(label.status[c]) for c in colors]))
            tops.append(torch.tensor([label.tops[c] / HEIGHT_SCALE for c in colors]))
        if not logits:
            return None
        out = torch.cat(logits)
        k, s = len(FACTS), len(PIECE_STATUSES)
        return (nn.functional.binary_cross_entropy_with_logits(out[:, :k], torch.cat(facts).to(out.dtype))
                + nn.functional.cross_entropy(out[:, k:k + s], torch.cat(statuses))
                + nn.functional.smooth_l1_loss(out[:, -1], torch.cat(tops).to(out.dtype)))


def color_list_positions(ids: Sequence[int], tokenizer) -> dict[str, int]:
    """Token index of each colour in the prompt's colour list (after the last
    "list :"), for one row of token ids."""
    list_id = tokenizer.convert_tokens_to_ids("list")
    color_ids = {tokenizer.convert_tokens_to_ids(c): c for c in COLORS}
    ids = list(ids)
    starts = [i for i, t in enumerate(ids) if t == list_id]
    if not starts:
        return {}
    found: dict[str, int] = {}
    period = tokenizer.convert_tokens_to_ids(".")
    for i in range(starts[-1] + 1, len(ids)):
        if ids[i] == period:
            break
        if ids[i] in color_ids:
            found.setdefault(color_ids[ids[i]], i)
    return found


class TowerCapture:
    """Keeps the vision tower's output tokens of the last forward pass (a hook), so the
    training loss can read the slots of every image of the batch."""

    def __init__(self, tower: nn.Module) -> None:
        self.tokens: torch.Tensor | None = None
        self._handle = tower.register_forward_hook(self._keep)

    def _keep(self, module, inputs, output) -> None:
        self.tokens = output.last_hidden_state

    def close(self) -> None:
        self._handle.remove()


# ------------------------------------------------------------------------- probes


def _tokens(tower, processor, paths: Sequence[str]) -> torch.Tensor:
    """The frozen tower's tokens [N, T, D] of the frames at ``paths``."""
    with torch.inference_mode():
        return torch.cat([tower(p.to(tower.dtype)).last_hidden_state.float() for p in _frames(processor, paths)])


def _fit_linear(x: torch.Tensor, y: torch.Tensor, steps: int = 300, seed: int = 0) -> nn.Linear:
    """Logistic regression (multi-label, one logit per column of y), full batch."""
    torch.manual_seed(seed)
    mean, std = x.mean(0), x.std(0) + 1e-5
    head = nn.Linear(x.shape[1], y.shape[1])
    optimizer = torch.optim.LBFGS(head.parameters(), lr=0.5, max_iter=steps, line_search_fn="strong_wolfe")
    xn = (x - mean) / std

    def closure():
        optimizer.zero_grad()
        loss = nn.functional.binary_cross_entropy_with_logits(head(xn), y) + 1e-4 * head.weight.pow(2).sum()
        loss.backward()
        return loss

    optimizer.step(closure)
    with torch.no_grad():  # fold the normalisation in
        head.weight.div_(std)
        head.bias.sub_((head.weight * mean).sum(1))
    return head


def _sample_states(root: Path, held_out_from: int, train: bool, limit: int | None, seed: int):
    rows = json.loads((root / "llava.json").read_text())
    rows = [r for r in rows if r.get("kind", "propose") == "propose"
            and is_held_out(int(r["task"]), held_out_from) != train]
    random.Random(seed).shuffle(rows)
    states = []
    for row in rows:
        label = state_labels(root, int(row["task"]), int(row["init_seed"]), int(row["t"]))
        if label is not None:
            states.append(([str(root / p) for p in row["image"]], label))
        if limit is not None and len(states) >= limit:
            break
    return states


def _training_and_held_out_states(data: Sequence[str], held_out: str, held_out_from: int, limit: int,
                                  held_out_limit: int, seed: int) -> tuple[list, list]:
    """Up to ``limit`` labelled states of training boards drawn from ``data`` and up to
    ``held_out_limit`` of held-out boards from ``held_out``; refuses none of either."""
    states = []
    for root in data:
        states += _sample_states(Path(root), held_out_from, True, None, seed)
    random.Random(seed).shuffle(states)
    states = states[:limit]
    scored = _sample_states(Path(held_out), held_out_from, False, held_out_limit, seed)
    if not states or not scored:
        raise ValueError(f"no labelled states (episodes need piece_facts): {len(states)} training states in "
                         f"{list(data)}, {len(scored)} held-out in {held_out}")
    return states, scored


def probe_perception(policy, train_data: str | Path, held_out_data: str | Path, held_out_from: int = HELD_OUT_FROM,
                     train_states: int = 3000, held_out_states: int = 2000, seed: int = 0) -> dict:
    """Linear probes on the frozen tower of ``policy`` (a VLMPolicy with the colour-slot
    tower): per colour, the current frame's slot -> each fact; per ordered pair of
    colours, the goal frame's two slots -> must-precede. Fitted on states of training
    boards, scored on states of held-out boards; accuracy by class, beside the share
    of the majority class (what a probe that sees nothing scores)."""
    tower = policy.model.model.vision_tower
    processor = policy.processor
    fitted = _sample_states(Path(train_data), held_out_from, True, train_states, seed)
    scored = _sample_states(Path(held_out_data), held_out_from, False, held_out_states, seed)
    if not fitted or not scored:
        raise ValueError(f"no labelled states (episodes need piece_facts): {len(fitted)} training, "
                         f"{len(scored)} held-out")

    def features(states):
        goal = _tokens(tower, processor, [s[0][0] for s in states])
        current = _tokens(tower, processor, [s[0][1] for s in states])
        fact_x, fact_y, pair_x, pair_y = [], [], [], []
        for (_, label), g, c in zip(states, goal, current, strict=True):
            slots = {col: COLORS.index(col) for col in label.colors}
            for col in label.colors:
                fact_x.append(c[slots[col]])
                fact_y.append([float(label.facts[col][f]) for f in FACTS])
            for a in label.colors:
                for b in label.colors:
                    if a != b:
                        pair_x.append(torch.cat([g[slots[a]], g[slots[b]], g[slots[a]] * g[slots[b]]]))
                        pair_y.append([float(label.precedes[(a, b)])])
        return (torch.stack(fact_x), torch.tensor(fact_y), torch.stack(pair_x), torch.tensor(pair_y))

    fx, fy, px, py = features(fitted)
    hx, hy, hpx, hpy = features(scored)
    fact_head, pair_head = _fit_linear(fx, fy), _fit_linear(px, py)
    report: dict = {"train_states": len(fitted), "held_out_states": len(scored), "facts": {}, "precedes": {}}
    with torch.no_grad():
        predicted = fact_head(hx) > 0
        for k, name in enumerate(FACTS):
            report["facts"][name] = _by_class(predicted[:, k], hy[:, k] > 0.5)
        report["precedes"] = _by_class((pair_head(hpx) > 0)[:, 0], hpy[:, 0] > 0.5)
    return report


def _by_class(predicted: torch.Tensor, truth: torch.Tensor) -> dict:
    counts = Counter(bool(t) for t in truth.tolist())
    right = Counter(bool(t) for t, p in zip(truth.tolist(), predicted.tolist(), strict=True) if t == p)
    n = len(truth)
    return {
        "cases": n,
        "accuracy": round(sum(right.values()) / max(1, n), 4),
        "majority_share": round(max(counts.values()) / max(1, n), 4),
        "by_class": {str(k): {"cases": counts[k], "accuracy": round(right[k] / counts[k], 4)}
                     for k in (True, False) if counts[k]},
    }


# ----------------------------------------------------------- perception pre-training


@dataclass
class TowerPretraining:
    """``pretrain_tower``'s settings: the tower and the read-out heads of
    :class:`PerceptionHeads` trained alone on the perception labels of collected
    frames (no language model in the loop, so a step costs a tenth of a VLM step)."""

    data: list[str]
    held_out: str  # a collect directory of boards >= held_out_from, scored at the end
    steps: int = 1500
    batch_size: int = 32  # states (two frames each: goal and current)
    lr: float = 2e-3
    max_states: int = 20000  # training states drawn from ``data`` (their frames are kept in memory)
    held_out_from: int = HELD_OUT_FROM
    held_out_states: int = 1000
    seed: int = 0


def pretrain_tower(model, processor, settings: TowerPretraining, progress: bool = True,
                   log: TrainingLog | None = None) -> dict:
    """Train ``model``'s colour-slot tower in place on every labelled state's facts
    (current frame), must-precede pairs and goal tops (goal frame); returns the
    held-out accuracies by fact (``upright`` scored on pieces off their goal, where it
    decides reorient), of must-precede, and of the order the predicted tops give the
    related pairs (``height_order``). ``log`` gets every step's loss and learning rate,
    and the held-out accuracies at the end."""
    from tqdm import tqdm

    from .train import FrameCache

    tower = model.model.vision_tower
    if not hasattr(tower, "slot_inputs"):
        raise ValueError(f"pre-training needs a colour-slot vision tower, this model has {type(tower).__name__}")
    states, scored = _training_and_held_out_states(settings.data, settings.held_out, settings.held_out_from,
                                                   settings.max_states, settings.held_out_states, settings.seed)
    heads = PerceptionHeads(tower.config.hidden_size)
    params = list(tower.parameters()) + list(heads.parameters())
    optimizer = torch.optim.AdamW(params, lr=settings.lr, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: min(1.0, (step + 1) / 50) * 0.5 * (1 + np.cos(np.pi * step / max(1, settings.steps))))
    frames = FrameCache(processor)

    def tokens(batch):
        pixels = frames.pixels([s[0][0] for s in batch] + [s[0][1] for s in batch]).to(tower.dtype)
        out = tower(pixels).last_hidden_state
        return out[: len(batch)], out[len(batch):]

    rng = random.Random(settings.seed)
    log = (log or TrainingLog(None, "vision")).open(total_steps=settings.steps, config=asdict(settings))
    tower.train()
    losses = []
    bar = tqdm(range(settings.steps), desc="vision", disable=not progress)
    for step in bar:
        batch = rng.sample(states, min(settings.batch_size, len(states)))
        goal, current = tokens(batch)
        loss = heads.loss(goal, current, [s[1] for s in batch])
        optimizer.zero_grad()
        loss.backward()
        lr = optimizer.param_groups[0]["lr"]
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
        log.step(step + 1, losses[-1], lr)
        bar.set_postfix(loss=f"{np.mean(losses[-50:]):.4f}")
    tower.eval()
    with torch.no_grad():
        report = _score_heads(heads, [tokens(scored[i:i + 64]) for i in range(0, len(scored), 64)], scored)
    log.eval(settings.steps, report)
    log.close()
    final = float(np.mean(losses[-50:])) if losses else None
    return {"steps": settings.steps, "train_states": len(states), "final_loss": final,
            **report}


def _score_heads(heads: PerceptionHeads, tokens: list, states: list) -> dict:
    predicted: dict[str, list[bool]] = {f: [] for f in (*FACTS, "upright_off_goal", "precedes", "height_order")}
    truth: dict[str, list[bool]] = {k: [] for k in predicted}
    labels = iter(s[1] for s in states)
    for goal, current in tokens:
        for b in range(goal.shape[0]):
            label = next(labels)
            fact_logits, scores, height = heads.predict(goal[b], current[b], [COLORS.index(c) for c in label.colors])
            facts = (fact_logits > 0).tolist()
            for k, color in enumerate(label.colors):
                for j, name in enumerate(FACTS):
                    predicted[name].append(facts[k][j])
                    truth[name].append(label.facts[color][name])
                if not label.facts[color]["at_goal"]:
                    predicted["upright_off_goal"].append(facts[k][2])
                    truth["upright_off_goal"].append(label.facts[color]["upright"])
            for x, first in enumerate(label.colors):
                for y, second in enumerate(label.colors):
                    if x != y:
                        predicted["precedes"].append(bool(scores[x, y] > 0))
                        truth["precedes"].append(label.precedes[(first, second)])
                        if label.precedes[(first, second)] or label.precedes[(second, first)]:  # related
                            predicted["height_order"].append(bool(height[x] < height[y]))
                            truth["height_order"].append(label.precedes[(first, second)])
    return {name: _by_class(torch.tensor(predicted[name]), torch.tensor(truth[name])) for name in predicted}


def pretrain_checkpoint(settings: TowerPretraining, out: str | Path, init: str | None = None,
                        spec: dict | None = None, progress: bool = True, grow: bool = False,
                        report_to: Sequence[str] = ()) -> dict:
    """Build (or load ``init``; with ``spec["vision"]`` its tower is replaced by a fresh
    one of that kind, or with ``grow`` grown into it keeping its weights,
    :func:`model.grow_vision_tower`), pre-train the tower, save a plain VLM checkpoint
    to ``out`` (the start of ``train-vlm --init``) with ``vision_record.json`` beside it;
    the curves go to ``out/metrics.jsonl`` and the reporters of ``report_to``."""
    import time

    from services.common.provenance import provenance

    from .model import (
        TinyLlavaSpec,
        VLMPolicy,
        build_processor,
        build_tiny_model,
        build_tokenizer,
        grow_vision_tower,
        replace_vision_tower,
    )

    log = TrainingLog(out, "vision", report_to)
    torch.manual_seed(settings.seed)
    spec = dict(spec or {})
    if grow and not (init and "vision" in spec):
        raise ValueError("growing a tower needs --init (the checkpoint whose tower grows) and --spec vision=NAME")
    if init:
        policy = VLMPolicy.load(init)
        model, processor = policy.model, policy.processor
        if grow:
            model, processor = grow_vision_tower(model, processor, TinyLlavaSpec(**spec))
        elif "vision" in spec:
            model, processor = replace_vision_tower(model, processor, TinyLlavaSpec(**spec), settings.seed)
    else:
        tiny = TinyLlavaSpec(**spec)
        tokenizer = build_tokenizer()
        processor, model = build_processor(tokenizer, tiny), build_tiny_model(tiny, tokenizer, seed=settings.seed)
    started = time.time()
    report = pretrain_tower(model, processor, settings, progress, log)
    out = Path(out)
    VLMPolicy(model.eval(), processor, "pretraining").save(out)
    record = {"settings": {**settings.__dict__, "init": init, "spec": spec, "grow": grow}, **report,
              "train_seconds": round(time.time() - started, 1), **provenance(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "vision_record.json").write_text(json.dumps(record, indent=2) + "\n")
    return record


# What the goal frame shows of every piece: in its place, upright, not held
GOAL_FACTS = {"at_goal": True, "held": False, "upright": True, "misplaced": False}


def true_concepts(label: StateLabels, goal: bool) -> torch.Tensor:
    """What a frame truly shows, in the board-concepts tower's terms
    ([NUM_CLASSES, len(vision.CONCEPTS)], the surfaces' rows zero): the goal frame has
    every piece in the board, upright, with its top read, and which pieces must go in
    before it; a current frame has the state's facts, and the top of each piece in its
    goal (a piece stuck off its goal shows in the window with no goal top), and the
    relations only when it shows the goal (every piece in place)."""
    from .vision import CLASS_NAMES, CONCEPT_FACTS, CONCEPT_TOP_RANGE, CONCEPTS, RELATIONS

    rows = torch.zeros(len(CLASS_NAMES), len(CONCEPTS))
    shows_goal = goal or all(label.facts[c]["at_goal"] and not label.facts[c]["held"] for c in label.colors)
    first_relation = CONCEPTS.index(RELATIONS[0])
    for color in label.colors:
        facts = GOAL_FACTS if goal else label.facts[color]
        in_board = bool(facts["at_goal"])
        facts = {**facts, "present": True}
        row = CLASS_NAMES.index(color)
        rows[row, :first_relation] = torch.tensor(
            [*(float(facts.get(f, False)) for f in CONCEPT_FACTS),
             label.tops[color] / CONCEPT_TOP_RANGE if in_board else 0.0,
             float(in_board or bool(facts.get("misplaced", False)))])
        if shows_goal:
            for other in label.colors:
                if other != color and label.precedes[(other, color)]:
                    rows[row, first_relation + COLORS.index(other)] = 1.0
    return rows


def frame_label(path: str | Path) -> tuple[StateLabels | None, bool]:
    """The labels of the state a collected frame shows and whether it is the goal
    frame, from collect's layout ``ROOT/frames/TASK_INIT/{goal,NNN}.png``."""
    path = Path(path)
    try:
        task, init_seed = (int(x) for x in path.parent.name.split("_"))
        goal = path.stem == "goal"
        t = 0 if goal else int(path.stem)
    except ValueError as exc:
        raise ValueError(f"expected a collected frame ROOT/frames/TASK_INIT/(goal|NNN).png, got {path}") from exc
    root = path.parents[2]
    label = state_labels(root, task, init_seed, t)
    if label is None and not goal:
        record = _episode(str(root / "episodes" / f"{task}_{init_seed}.json"))
        if t == len(record["steps"]) and record.get("success"):
            # the frame after the last action of a success (a reflect example's future):
            # every piece in its goal, as in the goal frame
            return state_labels(root, task, init_seed, 0), True
    return label, goal


def corrupt_concepts(concepts: torch.Tensor, p: float, generator: torch.Generator) -> torch.Tensor:
    """The mistakes a concept reader makes, each with chance ``p``, on true concepts
    [images, NUM_CLASSES, len(CONCEPTS)]: a colour that is absent seen as present
    (with random facts and top), a present one missed (a row of zeros), each of a
    present colour's facts flipped; and every read top off by a little (sd 0.3 voxel).
    The surfaces' rows stay zero. Returns a new tensor."""
    from .vision import CONCEPT_FACTS, CONCEPT_TOP_RANGE, CONCEPTS, RELATIONS

    out = concepts.clone()
    colors = out[:, : len(COLORS)]
    present = colors[..., 0] > 0.5
    draw = torch.rand(colors.shape[:2], generator=generator)
    seen = ~present & (draw < p)
    missed = present & (draw < p)
    facts = slice(1, len(CONCEPT_FACTS))
    flips = present[..., None] & (torch.rand(colors[..., facts].shape, generator=generator) < p)
    colors[..., facts] = torch.where(flips, 1 - colors[..., facts], colors[..., facts])
    top, top_read = CONCEPTS.index("top"), CONCEPTS.index("top_read")
    jitter = 0.3 / CONCEPT_TOP_RANGE * torch.randn(colors.shape[:2], generator=generator)
    colors[..., top] = torch.where(colors[..., top_read] > 0.5, (colors[..., top] + jitter).clamp(0, 1),
                                   colors[..., top])
    relations = slice(CONCEPTS.index(RELATIONS[0]), len(CONCEPTS))
    # (row, column colour): two different colours of the puzzle
    pairs = present[:, :, None] & present[:, None, :] & ~torch.eye(len(COLORS), dtype=torch.bool)
    shows_goal = colors[..., relations].any(2).any(1)[:, None, None]  # frames with relations read
    flips = pairs & (torch.rand(pairs.shape, generator=generator) < p) & shows_goal
    colors[..., relations] = torch.where(flips, 1 - colors[..., relations], colors[..., relations])
    noise = (torch.rand(colors.shape, generator=generator) < 0.5).float()
    noise[..., 0] = 1.0
    noise[..., top] = torch.rand(colors.shape[:2], generator=generator) * 0.6 * noise[..., top_read]
    noise[..., relations] = 0.0
    colors[seen] = noise[seen]
    colors[missed] = 0.0
    colors[..., relations] *= (colors[..., :1] > 0.5)[:, None, :, 0].float()  # a missed colour precedes nothing
    return out


@lru_cache(maxsize=200_000)
def frame_concepts(path: str) -> torch.Tensor:
    """:func:`true_concepts` of a collected frame (teacher forcing in train-vlm)."""
    label, goal = frame_label(path)
    if label is None:
        raise ValueError(f"{path}: its episode records no piece_facts (collected before they were recorded)")
    return true_concepts(label, goal)


@dataclass
class ConceptPretraining:
    """``pretrain_concepts_checkpoint``'s settings: the concept head (the facts of
    vision.CONCEPT_FACTS per colour, from the frozen slot tokens of current frames)
    fitted on labelled states of training boards, scored on held-out ones."""

    data: list[str]
    held_out: str
    states: int = 4000  # training states sampled from ``data`` (one current frame each)
    held_out_states: int = 1000
    held_out_from: int = HELD_OUT_FROM
    seed: int = 0


def fit_concept_head(tower, processor, settings: ConceptPretraining) -> dict:
    """Fit ``tower.concept_head`` (logistic regressions on the frozen slot tokens: of
    every colour whether it is present, of the present ones their facts) and score the
    read concepts on held-out frames, by fact and class; the tops too, as the share
    of related pairs the goal frame's read tops order."""
    fitted, scored = _training_and_held_out_states(settings.data, settings.held_out, settings.held_out_from,
                                                   settings.states, settings.held_out_states, settings.seed)
    from .vision import CONCEPT_FACTS, CONCEPTS

    # presence on every colour's slot; the facts on the present pieces' slots only (one
    # boundary for both costs at_goal 3 points and upright 5: absent slots look unlike either).
    # Fitted on the goal frames too: there more pieces hide under others (a head fitted on
    # current frames alone found 87 % of the goal's pieces, 92 % of those in place elsewhere)
    every, present, facts = [], [], []
    tokens = _slot_tokens(tower, processor, [p for s in fitted for p in s[0][:2]])
    for k, (_, label) in enumerate(fitted):
        for t, truth in ((tokens[2 * k], dict.fromkeys(label.colors, GOAL_FACTS)), (tokens[2 * k + 1], label.facts)):
            for color in COLORS:
                every.append(t[COLORS.index(color)])
                present.append([float(color in label.colors)])
                if color in label.colors:
                    facts.append((t[COLORS.index(color)], [float(truth[color].get(f, False))
                                                           for f in CONCEPT_FACTS[1:]]))
    presence = _fit_linear(torch.stack(every), torch.tensor(present))
    head = _fit_linear(torch.stack([x for x, _ in facts]), torch.tensor([y for _, y in facts]))
    with torch.no_grad():
        tower.concept_head.weight.copy_(torch.cat([presence.weight, head.weight]))
        tower.concept_head.bias.copy_(torch.cat([presence.bias, head.bias]))
    tower.clear_token_cache()
    predicted: dict[str, list[bool]] = {name: [] for name in (*CONCEPT_FACTS, "present_in_goal", "upright_off_goal",
                                                              "top_order")}
    truth: dict[str, list[bool]] = {name: [] for name in predicted}
    for start in range(0, len(scored), 64):
        chunk = scored[start:start + 64]
        read = _read_concepts(tower, processor, [p for s in chunk for p in s[0][:2]])
        for b, (_, label) in enumerate(chunk):
            goal, current = read[2 * b], read[2 * b + 1]
            for color in COLORS:
                predicted["present"].append(bool(current[COLORS.index(color), 0] > 0.5))
                truth["present"].append(color in label.colors)
                predicted["present_in_goal"].append(bool(goal[COLORS.index(color), 0] > 0.5))
                truth["present_in_goal"].append(color in label.colors)
            for color in label.colors:
                row = current[COLORS.index(color)]
                for j, name in enumerate(CONCEPT_FACTS[1:], 1):
                    predicted[name].append(bool(row[j] > 0.5))
                    truth[name].append(bool(label.facts[color].get(name, False)))
                if not label.facts[color]["at_goal"]:
                    predicted["upright_off_goal"].append(bool(row[CONCEPTS.index("upright")] > 0.5))
                    truth["upright_off_goal"].append(label.facts[color]["upright"])
            top = CONCEPTS.index("top")
            for first in label.colors:
                for second in label.colors:
                    if first != second and (label.precedes[(first, second)] or label.precedes[(second, first)]):
                        predicted["top_order"].append(bool(goal[COLORS.index(first), top]
                                                           < goal[COLORS.index(second), top]))
                        truth["top_order"].append(label.precedes[(first, second)])
    return {"fitted_states": len(fitted), "fitted_cases": len(facts), "held_out_states": len(scored),
            **{name: _by_class(torch.tensor(predicted[name]), torch.tensor(truth[name])) for name in predicted}}


def _frames(processor, paths: Sequence[str], batch: int = 32):
    from PIL import Image

    for start in range(0, len(paths), batch):
        images = []
        for p in paths[start:start + batch]:
            with Image.open(p) as im:
                images.append(im.convert("RGB"))
        yield processor.image_processor(images, return_tensors="pt")["pixel_values"]


def _slot_tokens(tower, processor, paths: Sequence[str]) -> torch.Tensor:
    """The board-concepts tower's slot tokens under its bottleneck [N, T, D]."""
    with torch.inference_mode():
        return torch.cat([tower._slot_tokens(p.to(tower.dtype)).float() for p in _frames(processor, paths)])


def _read_concepts(tower, processor, paths: Sequence[str]) -> torch.Tensor:
    with torch.inference_mode():
        return torch.cat([tower.read_concepts(p.to(tower.dtype)).float() for p in _frames(processor, paths)])


def pretrain_concepts_checkpoint(settings: ConceptPretraining, out: str | Path, init: str) -> dict:
    """Load ``init`` (a board-heights checkpoint, grown into board-concepts: the concept
    embedding and mixer start afresh; or a board-concepts one, refitted), fit the
    concept head, save the checkpoint to ``out`` with ``concepts_record.json``."""
    import time

    from services.common.provenance import provenance

    from .model import TinyLlavaSpec, VLMPolicy, grow_vision_tower
    from .vision import ColorSlotVisionModel

    policy = VLMPolicy.load(init)
    model, processor = policy.model, policy.processor
    tower = model.model.vision_tower
    if not isinstance(tower, ColorSlotVisionModel) or not tower.config.height_channels:
        raise ValueError(f"the concept head needs a board-heights tower (pretrain-heights), {init} has "
                         f"{type(tower).__name__}" + ("" if not isinstance(tower, ColorSlotVisionModel)
                                                      else " without a height reader"))
    grown = not tower.config.concept_hidden
    if grown:
        c = tower.config
        spec = TinyLlavaSpec(vision="board-concepts", image_size=c.image_size, vision_hidden=c.hidden_size,
                             vision_layers=c.num_hidden_layers, vision_heads=c.num_attention_heads)
        torch.manual_seed(settings.seed)
        model, processor = grow_vision_tower(model, processor, spec)
        tower = model.model.vision_tower
        tower.pair_reader.restart()
    started = time.time()
    report = fit_concept_head(tower.eval(), processor, settings)
    out = Path(out)
    VLMPolicy(model.eval(), processor, "pretraining").save(out)
    record = {"settings": {**settings.__dict__, "init": init, "grown": grown}, **report,
              "train_seconds": round(time.time() - started, 1), **provenance(),
              "finished_at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out / "concepts_record.json").write_text(json.dumps(record, indent=2) + "\n")
    return record
