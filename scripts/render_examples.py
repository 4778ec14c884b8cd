"""Render the goal and initial images of a few boards, as the VLM sees them.

    .venv/bin/python scripts/render_examples.py --seeds 1000005 1000008 --out docs/boards.png
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
from PIL import Image, ImageDraw  # noqa: E402

from services.sim_worker.assembly.env import AssemblyEnv, TaskConfig  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, nargs="+", default=[1000005, 1000008])
    parser.add_argument("--init-seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--out", default="docs/boards.png")
    args = parser.parse_args()
    rows = []
    for seed in args.seeds:
        env = AssemblyEnv(TaskConfig(seed=seed))
        goal, initial = env.reset(args.init_seed, (args.size, args.size))
        pair = Image.fromarray(np.concatenate([goal, np.full((args.size, 8, 3), 255, np.uint8), initial], axis=1))
        canvas = Image.new("RGB", (pair.width, pair.height + 18), "white")
        canvas.paste(pair, (0, 18))
        edges = ", ".join(f"{env.colors[a]}<{env.colors[b]}" for a, b in env.board.edges)
        ImageDraw.Draw(canvas).text(
            (4, 3), f"board {seed}, init_seed {args.init_seed}: goal | initial   ({len(env.colors)} pieces)",
            fill="black"
        )
        rows.append(canvas)
        print(f"board {seed}: colours {env.colors}; edges (first before second): {edges}")
    sheet = Image.new("RGB", (rows[0].width, sum(r.height for r in rows)), "white")
    y = 0
    for row in rows:
        sheet.paste(row, (0, y))
        y += row.height
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
