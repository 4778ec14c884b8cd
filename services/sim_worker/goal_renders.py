"""Goal frames of many boards, rendered without rollouts, in resumable shards.

The goal's order is one number per colour (its top in the goal, issue 17:
``perception.goal_tops``), and reading it off a goal frame gets better with every
board seen: a read-out trained on 2400 boards orders 90 % of the related pairs, on
640 boards 86 % (docs/vlm.md). A goal frame needs no episode, only the board and its
pose, so they come as cheap as the generator: about 0.2 s a board (the renderer's
set-up; each further pose of the same board about 5 ms).

A shard is one ``.npz`` of ``shard_size`` boards x ``inits`` poses: ``seeds`` and
``init_seeds`` [n] and ``images`` [n, H, W, 3] uint8, each image what
``AssemblyEnv.reset(init_seed)`` returns as the goal. Shards are written whole
(``write_atomic``) and a shard already on disk is not rendered again, so an
interrupted run resumes where it stopped.
"""

from __future__ import annotations

import io
import multiprocessing
import time
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.common.files import write_atomic

GOAL_IMAGE_SIZE = 224  # the collected frames' size


@dataclass(frozen=True)
class GoalShard:
    first: int  # board seeds first..last, inclusive
    last: int
    inits: int  # poses per board: init seeds 0..inits-1

    @property
    def name(self) -> str:
        return f"goals-{self.first:07d}-{self.last:07d}-x{self.inits}.npz"


def plan_shards(first: int, last: int, shard_size: int, inits: int) -> list[GoalShard]:
    if first < 0 or last < first:
        raise ValueError(f"board seeds must be 0 <= first <= last, got {first}-{last}")
    if shard_size < 1 or inits < 1:
        raise ValueError(f"shard_size and inits must be >= 1, got {shard_size} and {inits}")
    return [GoalShard(lo, min(last, lo + shard_size - 1), inits) for lo in range(first, last + 1, shard_size)]


def render_shard(shard: GoalShard, size: int = GOAL_IMAGE_SIZE) -> dict[str, np.ndarray]:
    from .assembly.env import AssemblyEnv, TaskConfig

    seeds, init_seeds, images = [], [], []
    for seed in range(shard.first, shard.last + 1):
        env = AssemblyEnv(TaskConfig(seed))
        try:
            for init_seed in range(shard.inits):
                images.append(env.render_goal(init_seed, (size, size)))
                seeds.append(seed)
                init_seeds.append(init_seed)
        finally:
            env.close()
    return {"seeds": np.array(seeds, dtype=np.int64), "init_seeds": np.array(init_seeds, dtype=np.int64),
            "images": np.stack(images)}


def _render_to(shard: GoalShard, out: str, size: int) -> int:
    arrays = render_shard(shard, size)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **arrays)
    write_atomic(Path(out) / shard.name, buffer.getvalue())
    return len(arrays["seeds"])


def render_goal_shards(first: int, last: int, out: str | Path, inits: int = 1, shard_size: int = 250,
                       workers: int = 1, size: int = GOAL_IMAGE_SIZE, progress: bool = True) -> dict:
    """Render the goals of boards ``first``..``last`` (``inits`` poses each) into shards
    under ``out``, skipping shards already there; returns what was done."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    shards = plan_shards(first, last, shard_size, inits)
    todo = [s for s in shards if not (out / s.name).exists()]
    started, rendered = time.time(), 0
    if todo:
        # spawn: a forked MuJoCo/EGL context is not safe to reuse
        with ProcessPoolExecutor(max(1, min(workers, len(todo))), mp_context=multiprocessing.get_context("spawn")
                                 ) as pool:
            futures = {pool.submit(_render_to, s, str(out), size): s for s in todo}
            for done, future in enumerate(as_completed(futures), 1):
                rendered += future.result()
                if progress:
                    shard = futures[future]
                    print(f"goals: shard {shard.first}-{shard.last} done ({done}/{len(todo)}, "
                          f"{time.time() - started:.0f} s)", flush=True)
    return {"shards": len(shards), "rendered_shards": len(todo), "skipped_shards": len(shards) - len(todo),
            "rendered_goals": rendered, "seconds": round(time.time() - started, 1), "out": str(out)}


def load_goal_shards(dirs: Sequence[str | Path]) -> Iterator[tuple[int, int, np.ndarray]]:
    """(board seed, init seed, goal image) of every shard under ``dirs``, in name order."""
    for root in dirs:
        paths = sorted(Path(root).glob("goals-*.npz"))
        if not paths:
            raise ValueError(f"no goal shards (goals-*.npz) under {root}: render them with `reflectvlm render-goals`")
        for path in paths:
            with np.load(path) as shard:
                for seed, init_seed, image in zip(shard["seeds"], shard["init_seeds"], shard["images"], strict=True):
                    yield int(seed), int(init_seed), image
