"""Would a closer goal view make the goal's order readable? (issue 17 exploration)

Renders the assembled goal of boards ``--seeds`` (init seed 0) three ways: the
observer camera's frame (the board window as the board-pairs tower cuts it, 76 px
at 224), a close-up along the observer's line of sight, and a close-up from
straight above. Then, 80/20 split by board, it trains the small CNN of
``probe_pair_conv.py`` on the view's RGB plus soft masks from the checkpoint's
pixel classifier, and prints held-out accuracy per view, for one of two read-outs:

- ``pair``: per ordered pair (both colours' masks), must-precede;
- ``height``: per colour (its mask), the piece's top height above the base in the
  goal (voxels). On the pairs that are related at all (84 %), must-precede is
  exactly "the lower top goes first" (``--facts`` shows it from the generator), so
  the lowest piece not yet in is always ready: one number per colour would do.

    python scripts/probe_goal_view.py --checkpoint results/vlm/boardslots-run4 \
        --seeds 0-799 --views window,closeup,top --epochs 10
    python scripts/probe_goal_view.py --checkpoint results/vlm/boardslots-run4 --readout height --views window
    python scripts/probe_goal_view.py --facts --seeds 0-399
"""

from __future__ import annotations

import argparse
import math
import random
import sys
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from services.common.actions import COLORS
from services.sim_worker.assembly.env import AssemblyEnv, TaskConfig
from services.sim_worker.assembly.generator import generate_board
from services.sim_worker.assembly.scene import BOARD_CENTER, CAMERA_POS, CAMERA_TARGET
from services.vlm_server.heights import order_of_tops
from services.vlm_server.perception import goal_tops, must_precede

sys.path.insert(0, str(Path(__file__).parent))
from probe_pair_features import load_board_tower, split_boards  # noqa: E402

CLOSEUP_LOOKAT = (float(BOARD_CENTER[0]), float(BOARD_CENTER[1]), 0.03)


def free_camera(view: str, distance: float) -> mujoco.MjvCamera:
    camera = mujoco.MjvCamera()
    camera.type = mujoco.mjtCamera.mjCAMERA_FREE
    camera.lookat[:] = CLOSEUP_LOOKAT
    camera.distance = distance
    camera.azimuth = 90.0  # looking along +y, the table's x to the right, as the observer
    if view == "top":
        camera.elevation = -89.9
    else:
        forward = np.subtract(CAMERA_TARGET, CAMERA_POS)
        camera.elevation = -math.degrees(math.atan2(-forward[2], forward[1]))
    return camera


def render_goals(seeds: list[int], size: int, distance: float, close_views=("closeup", "top")
                 ) -> dict[str, dict[int, np.ndarray]]:
    views: dict[str, dict[int, np.ndarray]] = {"frame": {}, **{view: {} for view in close_views}}
    for seed in seeds:
        env = AssemblyEnv(TaskConfig(seed))
        views["frame"][seed] = env.render_goal(0, (224, 224))  # the scene stays in the goal for the close-ups
        renderer = mujoco.Renderer(env.model, height=size, width=size)
        for view in close_views:
            renderer.update_scene(env.data, camera=free_camera(view, distance))
            views[view][seed] = renderer.render().copy()
        renderer.close()
        env.close()
    return views


def order_facts(seeds: list[int]) -> None:
    """How well one number per piece orders the related pairs, from the generator."""
    keys = {"top height": lambda p, b: p.bbox_hi[2], "vertical extent": lambda p, b: p.bbox_hi[2] - p.bbox_lo[2],
            "voxel count": lambda p, b: p.voxel_count}
    right, related, pairs = dict.fromkeys(keys, 0), 0, 0
    for seed in seeds:
        board, before = generate_board(seed), must_precede(seed)
        piece = {p.color: p for p in board.pieces}
        for (a, c), v in before.items():
            pairs += 1
            if v or before[(c, a)]:
                related += 1
                for name, key in keys.items():
                    right[name] += (key(piece[a], board) < key(piece[c], board)) == v
    print(f"{len(seeds)} boards: {related} of {pairs} ordered pairs related; must-precede on them is "
          + ", ".join(f"'{name} lower' {right[name] / related:.3f}" for name in keys))


def view_masks(tower, view: str, image: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    pixels = torch.tensor(image, dtype=torch.float32).permute(2, 0, 1)[None] / 255
    with torch.no_grad():
        if view == "window":
            return tower.board_masks(pixels)
        return pixels, tower.classifier(pixels).softmax(1)


def pair_inputs(tower, view: str, images: dict[int, np.ndarray], seeds: list[int]):
    inputs, labels = [], []
    for seed in seeds:
        window, masks = view_masks(tower, view, images[seed])
        for (first, second), before in must_precede(seed).items():
            inputs.append(torch.cat([window[0], masks[0, COLORS.index(first)][None],
                                     masks[0, COLORS.index(second)][None]]))
            labels.append(float(before))
    return torch.stack(inputs), torch.tensor(labels)


def height_inputs(tower, view: str, images: dict[int, np.ndarray], seeds: list[int]):
    inputs, labels = [], []
    for seed in seeds:
        window, masks = view_masks(tower, view, images[seed])
        for color, top in goal_tops(seed).items():
            inputs.append(torch.cat([window[0], masks[0, COLORS.index(color)][None]]))
            labels.append(float(top))
    return torch.stack(inputs), torch.tensor(labels)


def height_order(predicted: torch.Tensor, seeds: list[int]) -> tuple[float, float, float]:
    """(order on related pairs, must-precede given the true relatedness, mean absolute
    error in voxels) of predicted tops, listed in ``height_inputs``' order."""
    guesses, errors, k = [], [], 0
    for seed in seeds:
        guess = {}
        for color, top in goal_tops(seed).items():
            guess[color] = float(predicted[k])
            errors.append(abs(guess[color] - top))
            k += 1
        guesses.append(guess)
    scores = order_of_tops(guesses, seeds)
    return scores["order_on_related_pairs"], scores["precedes_given_relatedness"], sum(errors) / len(errors)


def train_and_score(train_x, train_y, test_x, test_y, epochs: int, seed: int, label: str,
                    readout: str = "pair", scored: list[int] = ()) -> float:
    torch.manual_seed(seed)
    rng = random.Random(seed)
    regress = readout == "height"
    scale = float(train_y.std()) if regress else 1.0
    net = torch.nn.Sequential(
        torch.nn.Conv2d(train_x.shape[1], 24, 3, padding=1), torch.nn.GELU(), torch.nn.MaxPool2d(2),
        torch.nn.Conv2d(24, 32, 3, padding=1), torch.nn.GELU(), torch.nn.MaxPool2d(2),
        torch.nn.Conv2d(32, 48, 3, padding=1), torch.nn.GELU(), torch.nn.AdaptiveMaxPool2d(1), torch.nn.Flatten(),
        torch.nn.Linear(48, 64), torch.nn.GELU(), torch.nn.Linear(64, 1))
    optimizer = torch.optim.AdamW(net.parameters(), 2e-3, weight_decay=1e-2)
    started, accuracy = time.time(), 0.0
    batch = 64 if regress else 128
    for epoch in range(epochs):
        net.train()
        order = torch.randperm(len(train_y))
        for start in range(0, len(order), batch):
            rows = order[start:start + batch]
            x = train_x[rows].flip(-1) if rng.random() < 0.5 else train_x[rows]
            if regress:
                loss = torch.nn.functional.smooth_l1_loss(net(x)[:, 0], train_y[rows] / scale)
            else:
                loss = torch.nn.functional.binary_cross_entropy_with_logits(net(x)[:, 0], train_y[rows])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
        net.eval()
        with torch.no_grad():
            out = torch.cat([net(test_x[i:i + 256])[:, 0] for i in range(0, len(test_y), 256)])
        if regress:
            accuracy, full, error = height_order(out * scale, scored)
            detail = f"order on related pairs {accuracy:.3f}, must-precede {full:.3f}, top error {error:.2f} voxels"
        else:
            accuracy = float(((out > 0).float() == test_y).float().mean())
            detail = f"held-out accuracy {accuracy:.3f}"
        print(f"{label} epoch {epoch + 1}: {detail} ({time.time() - started:.0f} s)", flush=True)
    return accuracy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", help="a board-slots or board-pairs checkpoint")
    parser.add_argument("--readout", choices=("pair", "height"), default="pair")
    parser.add_argument("--facts", action="store_true", help="only print how one number per piece orders pairs")
    parser.add_argument("--seeds", default="0-799", help="board seeds LO-HI (inclusive)")
    parser.add_argument("--views", default="window,closeup,top")
    parser.add_argument("--size", type=int, default=128, help="close-up render size in pixels")
    parser.add_argument("--distance", type=float, default=0.42, help="close-up camera distance (m)")
    parser.add_argument("--epochs", type=int, default=10)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    lo, hi = (int(x) for x in args.seeds.split("-"))
    if args.facts:
        return order_facts(list(range(lo, hi + 1)))
    if not args.checkpoint:
        parser.error("--checkpoint is needed unless --facts")
    tower = load_board_tower(args.checkpoint)
    started = time.time()
    wanted = args.views.split(",")
    views = render_goals(list(range(lo, hi + 1)), args.size, args.distance,
                         [view for view in ("closeup", "top") if view in wanted])
    print(f"rendered {hi - lo + 1} goals in {time.time() - started:.0f} s", flush=True)
    fit, scored = split_boards(views["frame"], args.seed)
    results = {}
    for view in wanted:
        images = views["frame" if view == "window" else view]
        inputs = height_inputs if args.readout == "height" else pair_inputs
        train_x, train_y = inputs(tower, view, images, fit)
        test_x, test_y = inputs(tower, view, images, scored)
        print(f"{view}: input {tuple(train_x.shape[1:])}, {args.readout} cases {len(train_y)} / {len(test_y)}, "
              f"held-out mean label {test_y.mean():.3f}", flush=True)
        results[view] = train_and_score(train_x, train_y, test_x, test_y, args.epochs, args.seed, view,
                                        args.readout, scored)
    print("final:", {view: round(acc, 3) for view, acc in results.items()})


if __name__ == "__main__":
    main()
