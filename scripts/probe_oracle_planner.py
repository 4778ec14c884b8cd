"""Can the language model plan when it sees perfectly? (issue 17 exploration)

Trains a checkpoint's language model (and projector) with its vision tower replaced
by an *oracle tower*: each image's colour slots carry the true facts of the frame's
pieces instead of what a network reads off the pixels (the current frame: in the
board, held, upright, stuck off its goal; the goal frame: each piece's top above the
base, and with ``--relations`` also which colours must go in before it). Everything
else is train-vlm's recipe (the same prompts, collate, answer loss with the shared
prefix, the colour-list read-out, AdamW with warm-up and cosine decay), then scores
next-action accuracy on held-out propose states as eval-vlm does (the candidate with
the highest log-probability, right when it is in the expert's acceptable set).

So the score says how far this language model and recipe get when perception is
solved: with tops only, what the height reader can give; with relations, what a
perfect reading of the goal gives.

    python scripts/probe_oracle_planner.py --init results/vlm/boardpairs-run6 --data data/expert \
        --held-out data/heldout --steps 800 --out runs/oracle-tops
"""

from __future__ import annotations

import argparse
import json
import math
import random
import time
from collections import Counter
from pathlib import Path

import numpy as np
import torch
from torch import nn
from transformers.modeling_outputs import BaseModelOutputWithPooling

from services.common.actions import COLORS, parse_action
from services.vlm_server.model import ScoreRequest, VLMPolicy, candidates_for
from services.vlm_server.perception import ColorListReadout, pick_up_regime, state_labels
from services.vlm_server.train import _readout_loss, _state_labels, collate, load_examples, loss_sharing_prefix
from services.vlm_server.vision import CLASS_NAMES, FOURIER_BANDS, TOKEN_GRID, fourier

FACT_NAMES = ("at_goal", "held", "upright", "misplaced")
TOP_RANGE = 16.0  # voxels: tops are written as top / TOP_RANGE (a tall goal is ~10)


def frame_features(path: str, relations: bool) -> np.ndarray:
    """[len(CLASS_NAMES), F] in [0, 1]: the true content of one frame, one row per
    class: in this board, goal frame, the current facts, the goal top, predecessors."""
    p = Path(path)
    root, episode, name = p.parents[2], p.parent.name, p.stem
    task, init_seed = (int(x) for x in episode.split("_"))
    goal = name == "goal"
    label = state_labels(root, task, init_seed, 0 if goal else int(name))
    width = 3 + len(FACT_NAMES) + (len(COLORS) if relations else 0)
    rows = np.zeros((len(CLASS_NAMES), width), dtype=np.float32)
    for color in label.colors:
        k = CLASS_NAMES.index(color)
        rows[k, 0] = 1.0
        rows[k, 1] = float(goal)
        if goal:
            rows[k, 2 + len(FACT_NAMES)] = label.tops[color] / TOP_RANGE
            if relations:
                for other in label.colors:
                    if label.precedes.get((other, color)):
                        rows[k, 3 + len(FACT_NAMES) + COLORS.index(other)] = 1.0
        else:
            rows[k, 2:2 + len(FACT_NAMES)] = [float(label.facts[color][f]) for f in FACT_NAMES]
    return rows


def oracle_image(path: str, side: int, relations: bool) -> np.ndarray:
    """An HxWx3 uint8 frame whose top-left corner holds ``frame_features`` (k/255
    survives the processor's rescale exactly), the rest black."""
    image = np.zeros((side, side, 3), dtype=np.uint8)
    f = frame_features(path, relations)
    image[: f.shape[0], : f.shape[1], 0] = np.round(f * 255).astype(np.uint8)
    return image


class OracleFrames:
    """Stands in for train.FrameCache in training: the oracle images as pixels."""

    def __init__(self, side: int, relations: bool) -> None:
        self.side, self.relations = side, relations
        self.tokens_per_image = TOKEN_GRID * TOKEN_GRID
        self.images: dict[str, np.ndarray] = {}

    def image(self, path: str) -> np.ndarray:
        if path not in self.images:
            self.images[path] = oracle_image(path, self.side, self.relations)
        return self.images[path]

    def pixels(self, paths) -> torch.Tensor:
        return torch.stack([torch.from_numpy(self.image(p)).permute(2, 0, 1) for p in paths]).float() / 255


class OracleTower(nn.Module):
    """Slot tokens from the true features: an MLP per class (on the features and the
    top's Fourier features) plus the class's slot embedding, global tokens as learnt
    constants, then a small mixer like the real tower's."""

    def __init__(self, width: int, hidden: int, layers: int = 2, heads: int = 4) -> None:
        super().__init__()
        self.width = width
        self.embed = nn.Sequential(nn.Linear(width + 2 * FOURIER_BANDS, hidden), nn.GELU(), nn.Linear(hidden, hidden))
        self.slot_embedding = nn.Parameter(torch.randn(len(CLASS_NAMES), hidden) * 0.02)
        self.global_tokens = nn.Parameter(torch.randn(TOKEN_GRID * TOKEN_GRID - len(CLASS_NAMES), hidden) * 0.02)
        layer = nn.TransformerEncoderLayer(hidden, heads, 2 * hidden, dropout=0.0, activation="gelu",
                                           batch_first=True, norm_first=True)
        self.mixer = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(hidden)

    def forward(self, pixel_values, output_hidden_states=None, return_dict=True, **kwargs):
        features = pixel_values[:, 0, : len(CLASS_NAMES), : self.width].float()
        top = features[..., 2 + len(FACT_NAMES):3 + len(FACT_NAMES)] * TOP_RANGE / 8.0
        slots = self.embed(torch.cat([features, fourier(top)], -1)) + self.slot_embedding
        glob = self.global_tokens.expand(len(features), -1, -1)
        tokens = self.norm(self.mixer(torch.cat([slots, glob], 1)))
        return BaseModelOutputWithPooling(last_hidden_state=tokens, pooler_output=tokens.mean(1),
                                          hidden_states=(tokens,))


def evaluate(policy: VLMPolicy, frames: OracleFrames, examples, batch_size: int = 8) -> dict:
    """eval-vlm's count (train.evaluate_accuracy) on the oracle images."""
    right, totals, regimes = Counter(), Counter(), Counter()
    for start in range(0, len(examples), batch_size):
        chunk = examples[start:start + batch_size]
        requests = [ScoreRequest(e.prompt, [frames.image(p) for p in e.images], candidates_for(e.colors))
                    for e in chunk]
        for e, ranked in zip(chunk, policy.score(requests), strict=True):
            verb = parse_action(e.answer).verb
            ok = ranked[0][0] in e.acceptable
            totals[verb] += 1
            right[verb] += ok
            if verb == "pick up":
                regime = pick_up_regime(state_labels(e.root, e.task, e.init_seed, e.t))
                regimes[regime] += 1
                regimes[regime + " right"] += ok
    n = sum(totals.values())
    return {"states": n, "accuracy": round(100 * sum(right.values()) / n, 1),
            "by_verb": {v: round(100 * right[v] / totals[v], 1) for v in sorted(totals)},
            "pick_up_by_regime": {r: round(100 * regimes[r + " right"] / regimes[r], 1)
                                  for r in ("build", "remove") if regimes[r]}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--init", required=True, help="checkpoint whose language model is trained")
    parser.add_argument("--data", action="append", required=True, help="training data (boards < 900)")
    parser.add_argument("--held-out", required=True, help="collect output of boards 900-999")
    parser.add_argument("--out", required=True, help="directory for the record")
    parser.add_argument("--relations", action="store_true", help="goal slots also carry their predecessors")
    parser.add_argument("--steps", type=int, default=800)
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--lr", type=float, default=5e-4)
    parser.add_argument("--tower-lr", type=float, default=1e-3)
    parser.add_argument("--readout-weight", type=float, default=1.0)
    parser.add_argument("--eval-states", type=int, default=1000)
    parser.add_argument("--eval-every", type=int, default=0, help="also score 300 held-out states every N steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.set_flush_denormal(True)
    torch.manual_seed(args.seed)
    policy = VLMPolicy.load(args.init)
    model, processor = policy.model, policy.processor
    frames = OracleFrames(processor.image_processor.crop_size["height"], args.relations)
    width = frame_features(load_examples([args.held_out])[0].images[0], args.relations).shape[1]
    model.model.vision_tower = OracleTower(width, model.config.vision_config.hidden_size)
    model.train()
    readout = ColorListReadout(model.config.text_config.hidden_size) if args.readout_weight else None
    tower_params = list(model.model.vision_tower.parameters())
    tower_ids = {id(p) for p in tower_params}
    rest = [p for p in model.parameters() if id(p) not in tower_ids] + (list(readout.parameters()) if readout else [])
    optimizer = torch.optim.AdamW([{"params": rest, "lr": args.lr}, {"params": tower_params, "lr": args.tower_lr}])
    warmup = max(1, args.steps // 30)
    scheduler = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: (s + 1) / warmup if s < warmup else
                                                  0.5 * (1 + math.cos(math.pi * (s - warmup) / (args.steps - warmup))))
    held = [e for e in load_examples([args.held_out]) if e.kind == "propose"]
    held = random.Random(0).sample(held, min(args.eval_states, len(held)))
    train_set = [e for e in load_examples(args.data) if e.kind == "propose" and e.task < 900]
    random.Random(args.seed).shuffle(train_set)
    started, losses = time.time(), []
    for step in range(args.steps):
        batch = [train_set[(step * args.batch_size + i) % len(train_set)] for i in range(args.batch_size)]
        inputs = collate(processor, batch, frames)
        if readout is None:
            loss = loss_sharing_prefix(model, inputs)
        else:
            loss, hidden, offset = loss_sharing_prefix(model, inputs, hidden=True)
            extra = _readout_loss(readout, processor.tokenizer, inputs["input_ids"], hidden, offset,
                                  _state_labels(batch))
            if extra is not None:
                loss = loss + args.readout_weight * extra
        loss.backward()
        torch.nn.utils.clip_grad_norm_([p for g in optimizer.param_groups for p in g["params"]], 1.0)
        optimizer.step()
        scheduler.step()
        optimizer.zero_grad(set_to_none=True)
        losses.append(float(loss.detach()))
        if (step + 1) % 100 == 0:
            print(f"step {step + 1}: loss {sum(losses[-100:]) / 100:.4f} ({time.time() - started:.0f} s)", flush=True)
        if args.eval_every and (step + 1) % args.eval_every == 0 and step + 1 < args.steps:
            model.eval()
            print(f"step {step + 1}: {json.dumps(evaluate(VLMPolicy(model, processor, 'oracle'), frames, held[:300]))}",
                  flush=True)
            model.train()
    train_seconds = time.time() - started
    model.eval()
    metrics = evaluate(VLMPolicy(model, processor, "oracle"), frames, held)
    record = {"args": vars(args), "train_seconds": round(train_seconds, 1), "train_examples": len(train_set),
              "final_loss": sum(losses[-50:]) / 50, "held_out": metrics}
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "oracle_record.json").write_text(json.dumps(record, indent=2) + "\n")
    print(json.dumps(record["held_out"]))


if __name__ == "__main__":
    main()
