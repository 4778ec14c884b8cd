"""The task sets: the one place that says which board seeds make up each set.

A task is a board seed (`generator.generate_board(seed)`). The evaluation set is the
paper's: the first boards from seed 1000000 upward with at least 5 pieces ("hard").
Training uses seeds 0-999, all sizes, which never reach the evaluation range (900-999
held out for scoring, see `is_held_out`; seeds from 1000 up to the evaluation range
may add training boards). ``hard:<a>-<b>`` picks the boards of a training range as
hard as the evaluation set's, where a policy's loops are.
"""

from __future__ import annotations

import re
from functools import cache

from services.sim_worker.assembly.generator import generate_board
from services.sim_worker.assembly.state import MAX_SEED

EVAL_SEED_START = 1_000_000
EVAL_MIN_PIECES = 5
TRAIN_SEEDS = range(0, 1000)

HELD_OUT_FROM = 900
EVAL_INIT_SEEDS = (0, 1, 2, 3, 4)
"""Initial-state seeds of the five evaluation runs: seed run s (0-4) resets every
task with init_seed = s, so run s of every method starts from the same table layouts."""

_EVAL_NAME = re.compile(r"eval(\d+)")
_RANGE_NAME = re.compile(r"(seeds|hard):(\d+)-(\d+)")
VALID_NAMES = ("eval100", "eval<N>", "train", "seeds:<a>-<b>", "hard:<a>-<b>")
HARD_SCAN_MAX = 10_000
"""Widest seed range a ``hard:<a>-<b>`` set may scan: each board is generated to count
its pieces (about 4 ms a board, so 10,000 seeds take some 40 s)."""


def is_held_out(seed: int, held_out_from: int = HELD_OUT_FROM) -> bool:
    """Does board ``seed`` stay out of training? The top of the training range
    (``held_out_from`` to 999) is kept for scoring, and the evaluation range never
    trains; the seeds between them (1000 to 999,999) are extra training boards, which
    no task set evaluates."""
    return held_out_from <= seed < TRAIN_SEEDS.stop or seed >= EVAL_SEED_START


def is_hard(seed: int) -> bool:
    """Is board ``seed`` as hard as an evaluation task (at least ``EVAL_MIN_PIECES`` pieces)?"""
    return len(generate_board(seed).pieces) >= EVAL_MIN_PIECES


def eval_task_seeds(count: int = 100) -> list[int]:
    """The first `count` seeds >= EVAL_SEED_START whose default board has >= 5 pieces."""
    if count < 0:
        raise ValueError(f"count must be >= 0, got {count}")
    return list(_eval_task_seeds(count))


@cache
def _eval_task_seeds(count: int) -> tuple[int, ...]:
    seeds, seed = [], EVAL_SEED_START
    while len(seeds) < count:
        if is_hard(seed):
            seeds.append(seed)
        seed += 1
    return tuple(seeds)


def task_set_size(name: str) -> int:
    """How many seeds the task set ``name`` holds, found without building it, except
    that a ``hard:<a>-<b>`` set generates its boards to count their pieces (a
    ValueError for an unknown name, an empty range or a hard range past
    ``HARD_SCAN_MAX`` seeds)."""
    if name == "train":
        return len(TRAIN_SEEDS)
    if match := _EVAL_NAME.fullmatch(name):
        return int(match.group(1))
    if match := _RANGE_NAME.fullmatch(name):
        kind, first, last = match.group(1), int(match.group(2)), int(match.group(3))
        if first > last:
            raise ValueError(f"empty seed range in {name!r}: {first} > {last}")
        if last > MAX_SEED:
            raise ValueError(f"seed range {name!r} ends past the largest board seed {MAX_SEED}")
        if kind == "seeds":
            return last - first + 1
        if last - first + 1 > HARD_SCAN_MAX:
            raise ValueError(f"{name!r} scans {last - first + 1} seeds; a hard:<a>-<b> set scans at most "
                             f"{HARD_SCAN_MAX} (each board is generated to count its pieces)")
        hard = len(_hard_seeds(first, last))
        if not hard:
            raise ValueError(f"{name!r} holds no board with at least {EVAL_MIN_PIECES} pieces")
        return hard
    raise ValueError(f"unknown task set {name!r}; valid names: {', '.join(VALID_NAMES)}")


def task_set(name: str, limit: int = 0) -> list[int]:
    """Seeds of a named task set; with ``limit``, only its first ``limit`` seeds (the
    rest are never built).

    "eval100": the 100 evaluation tasks; "eval<N>": the first N of that sequence;
    "train": seeds 0-999; "seeds:<a>-<b>": seeds a to b, both included;
    "hard:<a>-<b>": the seeds a to b whose board is as hard as an evaluation task's
    (at least ``EVAL_MIN_PIECES`` pieces), so that training visits what eval100 asks.
    """
    if limit < 0:
        raise ValueError(f"limit must be >= 0 (0: the whole set), got {limit}")
    size = task_set_size(name)
    count = min(size, limit) if limit else size
    if name == "train":
        return list(TRAIN_SEEDS[:count])
    if _EVAL_NAME.fullmatch(name):
        return eval_task_seeds(count)
    kind, first, last = _RANGE_NAME.fullmatch(name).groups()
    if kind == "hard":
        return list(_hard_seeds(int(first), int(last))[:count])
    return list(range(int(first), int(first) + count))


@cache
def _hard_seeds(first: int, last: int) -> tuple[int, ...]:
    return tuple(s for s in range(first, last + 1) if is_hard(s))
