"""Fixtures of the dynamics tests: a tiny InstructPix2Pix pipeline (32 px inside, a
few hundred kB) and a few synthetic transitions written as collect-transitions
writes them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from services.common.images import image_to_png_bytes
from services.dynamics_server.data import INDEX_FILE, Transition, split_name
from tests.fixtures import TINY_DYNAMICS, tiny_dynamics

torch.set_num_threads(1)

TINY = TINY_DYNAMICS
TINY_DICT = {"image_size": 32, "vae_channels": [8, 16], "unet_channels": [16, 32], "norm_groups": 8,
             "text_hidden": 32, "attention_head_dim": 8, "text_layers": 1}
SIDE = 48  # frames on disk (the model resizes to 32 and back)


tiny_model = tiny_dynamics


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("dyn") / "tiny-a"
    tiny_model(0).save(path)
    return path


@pytest.fixture(scope="session")
def tiny_checkpoint_b(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("dyn") / "tiny-b"
    tiny_model(1).save(path)
    return path


def scene(x: int, y: int, color=(220, 30, 30), side: int = SIDE) -> np.ndarray:
    """A grey table with one square piece at (x, y)."""
    img = np.full((side, side, 3), 120, dtype=np.uint8)
    img[y: y + 10, x: x + 10] = color
    return img


def write_transitions(root: Path, boards=(1, 2, 900), steps: int = 3) -> Path:
    """Episodes where ``pick up red`` lifts the red square 6 px and ``put down red``
    puts it back; frames as PNGs, the index as collect-transitions writes it."""
    root.mkdir(parents=True, exist_ok=True)
    lines = []
    for task in boards:
        episode = f"p0.5/{task}_0"
        frames = root / "p0.5" / "frames" / f"{task}_0"
        frames.mkdir(parents=True, exist_ok=True)
        x, y = 6 + 3 * (task % 5), 28
        images, actions = [scene(x, y)], []
        for t in range(steps):
            action = "pick up red" if t % 2 == 0 else "put down red"
            y = y - 6 if action == "pick up red" else y + 6
            images.append(scene(x, y))
            actions.append(action)
        for t, image in enumerate(images):
            (frames / f"{t:03d}.png").write_bytes(image_to_png_bytes(image))
        for t, action in enumerate(actions):
            tr = Transition(task=task, init=0, p=0.5, t=t, action=action, executed=True,
                            image=f"p0.5/frames/{task}_0/{t:03d}.png",
                            next_image=f"p0.5/frames/{task}_0/{t + 1:03d}.png", episode=episode,
                            expert_action=action, split=split_name(task))
            lines.append(json.dumps(tr.to_json()))
    (root / INDEX_FILE).write_text("\n".join(lines) + "\n")
    return root


@pytest.fixture(scope="session")
def transitions_dir(tmp_path_factory) -> Path:
    return write_transitions(tmp_path_factory.mktemp("transitions") / "data")
