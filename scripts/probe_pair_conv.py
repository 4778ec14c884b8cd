"""Can a small CNN over the board window, given a pair's two masks, read must-precede?
(issue 17 exploration; the learned counterpart of scripts/probe_pair_features.py)

Per ordered pair of a board's colours the input is the goal frame's board window at
full resolution (RGB) plus the two colours' soft masks from the checkpoint's window
classifier (5 channels, 76 x 76); three 3x3 convolutions, max-pooled, then an MLP
give the must-precede logit. Same boards and the same 80/20 split by board as
probe_pair_features.py (so the accuracies compare); left-right mirroring as
augmentation (the camera looks straight along the table's y axis).

    python scripts/probe_pair_conv.py --checkpoint results/vlm/boardslots-run4 \
        --data data/heldout --data data/expert --epochs 10
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from services.common.actions import COLORS
from services.vlm_server.perception import must_precede

sys.path.insert(0, str(Path(__file__).parent))
from probe_goal_view import train_and_score  # noqa: E402
from probe_pair_features import goal_frames, goal_window, load_board_tower, split_boards  # noqa: E402


def pair_inputs(tower, frames: dict[int, Path], seeds: list[int]) -> tuple[torch.Tensor, torch.Tensor]:
    inputs, labels = [], []
    for seed in seeds:
        window, masks = goal_window(tower, frames[seed])
        masks = masks[0]
        for (first, second), before in must_precede(seed).items():
            inputs.append(torch.cat([window[0], masks[COLORS.index(first)][None], masks[COLORS.index(second)][None]]))
            labels.append(float(before))
    return torch.stack(inputs), torch.tensor(labels)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a board-slots or board-pairs checkpoint")
    parser.add_argument("--data", action="append", required=True, help="collect output dir(s)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    tower = load_board_tower(args.checkpoint)
    frames = goal_frames(args.data)
    fit, scored = split_boards(frames, args.seed)
    train_x, train_y = pair_inputs(tower, frames, fit)
    test_x, test_y = pair_inputs(tower, frames, scored)
    print(f"boards {len(frames)} (train {len(fit)}), pairs {len(train_y)} / {len(test_y)}", flush=True)
    train_and_score(train_x, train_y, test_x, test_y, args.epochs, args.seed, "pair")


if __name__ == "__main__":
    main()
