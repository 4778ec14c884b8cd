"""Can the goal frame's order be read from pair statistics? (issue 17 exploration)

For each board (one goal frame per task seed found under the given collect
directories) the checkpoint's board-window pixel classifier gives soft class masks;
per ordered pair of the board's colours, a small MLP learns must-precede (the
transitive closure of the generator's edges) from

- ``stats``: the two colours' per-class window statistics (``vision.class_statistics``), or
- ``pairs``: the same plus both directions of ``vision.pair_statistics``,

trained on 80 % of the boards and scored on the other 20 % (split by board, seeded).
Prints held-out accuracy overall and by the kind of pair (a direct dependency edge,
one through the closure only, their reverses, unrelated).

    python scripts/probe_pair_features.py --checkpoint results/vlm/boardslots-run4 \
        --data data/heldout --data data/expert --distances 1,3
"""

from __future__ import annotations

import argparse
import json
import random
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from services.common.actions import COLORS
from services.sim_worker.assembly.generator import generate_board
from services.vlm_server.model import VLMPolicy
from services.vlm_server.perception import must_precede
from services.vlm_server.vision import ColorSlotVisionModel, class_statistics, pair_statistics


def load_board_tower(checkpoint: str) -> ColorSlotVisionModel:
    tower = VLMPolicy.load(checkpoint).model.model.vision_tower
    if getattr(tower.config, "board_box", None) is None:
        raise SystemExit(f"{checkpoint} has no board window (expected a board-slots or board-pairs tower)")
    return tower


def split_boards(frames: dict[int, Path], seed: int) -> tuple[list[int], list[int]]:
    """80 % of the boards to fit, 20 % to score, shuffled with ``seed``."""
    seeds = sorted(frames)
    random.Random(seed).shuffle(seeds)
    cut = int(len(seeds) * 0.8)
    return seeds[:cut], seeds[cut:]


def goal_window(tower: ColorSlotVisionModel, frame: Path) -> tuple[torch.Tensor, torch.Tensor]:
    """The goal frame's board window and its soft class masks, as the tower sees them."""
    pixels = torch.tensor(np.asarray(Image.open(frame).convert("RGB")), dtype=torch.float32).permute(2, 0, 1)[None]
    with torch.no_grad():
        return tower.board_masks(pixels / 255)


def goal_frames(roots: list[str]) -> dict[int, Path]:
    frames = {}
    for root in roots:
        for path in sorted(Path(root, "episodes").glob("*.json")):
            record = json.loads(path.read_text())
            frames.setdefault(int(record["task"]["seed"]), Path(root) / record["frames_dir"] / "goal.png")
    return frames


def pair_kind(seed: int, first: str, second: str, closure: dict) -> str:
    board = generate_board(seed)
    colors = [p.color for p in board.pieces]
    a, b = colors.index(first), colors.index(second)
    if (a, b) in board.edges:
        return "direct"
    if closure[(first, second)]:
        return "closure"
    if (b, a) in board.edges:
        return "reverse of direct"
    return "reverse of closure" if closure[(second, first)] else "unrelated"


def board_rows(tower: ColorSlotVisionModel, seed: int, frame: Path, distances: list[int]):
    window, masks = goal_window(tower, frame)
    with torch.no_grad():
        stats = class_statistics(masks, window, torch.nn.functional.adaptive_avg_pool2d(masks, 8), 8)[0]
        pairs = pair_statistics(masks, window, distances, 4)[0].view(len(stats), 4, len(stats), -1)
    closure = must_precede(seed)
    for (first, second), before in closure.items():
        i, j = COLORS.index(first), COLORS.index(second)
        both = torch.cat([stats[i], stats[j]])
        yield (both, torch.cat([pairs[i, :, j].flatten(), pairs[j, :, i].flatten(), both]), float(before),
               pair_kind(seed, first, second, closure))


def fit_and_score(train_x, train_y, test_x, test_y, steps: int = 3000, seed: int = 0) -> torch.Tensor:
    mean, std = train_x.mean(0), train_x.std(0) + 1e-4
    train_x, test_x = (train_x - mean) / std, (test_x - mean) / std
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(train_x.shape[1], 64), torch.nn.GELU(), torch.nn.Dropout(0.2),
                              torch.nn.Linear(64, 1))
    optimizer = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    generator = torch.Generator().manual_seed(seed)
    for _ in range(steps):
        rows = torch.randint(0, len(train_y), (256,), generator=generator)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(net(train_x[rows])[:, 0], train_y[rows])
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    net.eval()
    with torch.no_grad():
        return ((net(test_x)[:, 0] > 0).float() == test_y).float()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a board-slots or board-pairs checkpoint")
    parser.add_argument("--data", action="append", required=True, help="collect output dir(s)")
    parser.add_argument("--distances", default="1,3", help="pair_statistics distances in pixels")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(1)
    tower = load_board_tower(args.checkpoint)
    frames = goal_frames(args.data)
    fit, scored = split_boards(frames, args.seed)
    distances = [int(d) for d in args.distances.split(",")]
    splits = []
    for part in (fit, scored):
        rows = [row for s in part for row in board_rows(tower, s, frames[s], distances)]
        splits.append((torch.stack([r[0] for r in rows]), torch.stack([r[1] for r in rows]),
                       torch.tensor([r[2] for r in rows]), [r[3] for r in rows]))
    (train_stats, train_pairs, train_y, _), (test_stats, test_pairs, test_y, kinds) = splits
    print(f"boards {len(frames)} (train {len(fit)}), pairs {len(train_y)} / {len(test_y)}, "
          f"held-out share that must precede {test_y.mean():.3f}")
    for name, train_x, test_x in (("stats", train_stats, test_stats), ("pairs", train_pairs, test_pairs)):
        right = fit_and_score(train_x, train_y, test_x, test_y, seed=args.seed)
        by_kind = {k: f"{right[torch.tensor([x == k for x in kinds])].mean():.3f}" for k in sorted(set(kinds))}
        print(f"{name}: held-out accuracy {right.mean():.3f}  by kind {by_kind}")


if __name__ == "__main__":
    main()
