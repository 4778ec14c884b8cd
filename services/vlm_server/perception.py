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
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
from torch import nn

from services.common.actions import COLORS
from services.sim_worker.assembly.expert import PIECE_STATUSES
from services.sim_worker.assembly.generator import generate_board

FACTS = ("at_goal", "held", "upright")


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


@dataclass(frozen=True)
class StateLabels:
    """What is true in one collected state (frame t of an episode)."""

    colors: list[str]
    facts: dict[str, dict[str, bool]]  # colour -> FACTS
    precedes: dict[tuple[str, str], bool]
    status: dict[str, str]  # colour -> the expert's piece status (expert.PIECE_STATUSES)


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
    return StateLabels(list(record["colors"]), steps[t]["piece_facts"],
                       must_precede(int(spec["seed"]), int(spec.get("min_pieces", 2)), int(spec.get("max_pieces", 8))),
                       dict(steps[t].get("piece_status", {})))


class PerceptionHeads(nn.Module):
    """Read-outs from slot tokens: the current frame's facts per colour, and from the
    goal frame's tokens which colour must precede which (bilinear)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.facts = nn.Linear(hidden, len(FACTS))
        self.first = nn.Linear(hidden, hidden)
        self.second = nn.Linear(hidden, hidden)

    def loss(self, goal_tokens: torch.Tensor, current_tokens: torch.Tensor, labels: Sequence[StateLabels | None]
             ) -> torch.Tensor | None:
        """Mean binary cross-entropy over every labelled (colour, fact) and ordered pair;
        None when nothing in the batch is labelled."""
        fact_logits, fact_targets, pair_logits, pair_targets = [], [], [], []
        for b, label in enumerate(labels):
            if label is None:
                continue
            slots = [COLORS.index(c) for c in label.colors]
            fact_logits.append(self.facts(current_tokens[b, slots]))
            fact_targets.append(torch.tensor([[float(label.facts[c][f]) for f in FACTS] for c in label.colors]))
            first, second = self.first(goal_tokens[b, slots]), self.second(goal_tokens[b, slots])
            scores = first @ second.T / first.shape[-1] ** 0.5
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
        return facts + pairs


class ColorListReadout(nn.Module):
    """Read-outs from the language model's hidden state at each colour of the prompt's
    colour list: that piece's facts and its expert status. The answer has to name
    one of these colours, so teaching each colour word to gather its own piece's
    state from the image tokens gives the model dense supervision for exactly the
    binding (colour word <-> image slot) the answer needs; used in training only."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.out = nn.Linear(hidden, len(FACTS) + len(PIECE_STATUSES))

    def loss(self, hidden: torch.Tensor, positions: list[dict[str, int]], labels: Sequence[StateLabels | None]
             ) -> torch.Tensor | None:
        """``hidden`` [B, T, D]; ``positions[b]`` maps each colour of row b to its token
        index in the colour list."""
        logits, facts, statuses = [], [], []
        for b, label in enumerate(labels):
            if label is None or not positions[b] or not label.status:
                continue
            colors = [c for c in label.colors if c in positions[b]]
            logits.append(self.out(hidden[b, [positions[b][c] for c in colors]]))
            facts.append(torch.tensor([[float(label.facts[c][f]) for f in FACTS] for c in colors]))
            statuses.append(torch.tensor([PIECE_STATUSES.index(label.status[c]) for c in colors]))
        if not logits:
            return None
        out = torch.cat(logits)
        k = len(FACTS)
        return (nn.functional.binary_cross_entropy_with_logits(out[:, :k], torch.cat(facts).to(out.dtype))
                + nn.functional.cross_entropy(out[:, k:], torch.cat(statuses)))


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


def _tokens(tower, processor, paths: Sequence[str], batch: int = 32) -> torch.Tensor:
    """The frozen tower's tokens [N, T, D] of the frames at ``paths``."""
    from PIL import Image

    out = []
    with torch.inference_mode():
        for start in range(0, len(paths), batch):
            images = []
            for p in paths[start:start + batch]:
                with Image.open(p) as im:
                    images.append(im.convert("RGB"))
            pixels = processor.image_processor(images, return_tensors="pt")["pixel_values"]
            out.append(tower(pixels.to(tower.dtype)).last_hidden_state.float())
    return torch.cat(out)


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


def _sample_states(root: Path, held_out_from: int, train: bool, limit: int, seed: int):
    rows = json.loads((root / "llava.json").read_text())
    rows = [r for r in rows if r.get("kind", "propose") == "propose"
            and (int(r["task"]) < held_out_from) == train]
    random.Random(seed).shuffle(rows)
    states = []
    for row in rows:
        label = state_labels(root, int(row["task"]), int(row["init_seed"]), int(row["t"]))
        if label is not None:
            states.append(([str(root / p) for p in row["image"]], label))
        if len(states) >= limit:
            break
    return states


def probe_perception(policy, train_data: str | Path, held_out_data: str | Path, held_out_from: int = 900,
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
