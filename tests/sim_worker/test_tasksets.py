"""The task sets: which seeds, in which order, and the names that select them."""

from collections import Counter

import pytest

from services.sim_worker.assembly.generator import generate_board
from services.sim_worker.assembly.tasksets import (
    EVAL_INIT_SEEDS,
    EVAL_MIN_PIECES,
    EVAL_SEED_START,
    HARD_SCAN_MAX,
    TRAIN_SEEDS,
    eval_task_seeds,
    is_held_out,
    task_set,
    task_set_size,
)


@pytest.fixture(scope="module")
def eval100() -> list[int]:
    return eval_task_seeds(100)


@pytest.fixture(scope="module")
def scanned(eval100) -> dict:
    """seed -> board for every seed from the start of the eval range to its last task."""
    return {seed: generate_board(seed) for seed in range(EVAL_SEED_START, eval100[-1] + 1)}


def test_eval100_is_the_first_100_hard_boards(eval100, scanned):
    assert len(eval100) == 100
    assert eval100 == sorted(set(eval100))
    assert eval100[0] >= EVAL_SEED_START == 1_000_000 and EVAL_MIN_PIECES == 5
    hard = [seed for seed, board in scanned.items() if len(board.pieces) >= EVAL_MIN_PIECES]
    assert hard == eval100


def test_eval100_resembles_the_authors_difficulty(eval100, scanned):
    boards = [scanned[seed] for seed in eval100]
    counts = Counter(len(b.pieces) for b in boards)
    assert counts[5] + counts[6] >= 80, counts  # authors: 57 + 35
    assert counts[7] + counts[8] >= 1, counts  # authors: 6 + 2
    assert sum(b.depth() >= 3 for b in boards) >= 70
    assert sum(len(b.edges) for b in boards) / len(boards) >= 5


def test_eval_seeds_are_memoised_prefixes(eval100):
    assert eval_task_seeds(7) == eval100[:7]
    again = eval_task_seeds(100)
    assert again == eval100 and again is not eval100, "a fresh list each call"
    again.clear()
    assert eval_task_seeds(100) == eval100
    assert eval_task_seeds(0) == []


def test_named_sets(eval100):
    assert task_set("eval100") == eval100
    assert task_set("eval3") == eval100[:3]
    assert task_set("train") == list(range(1000)) == list(TRAIN_SEEDS)
    assert task_set("seeds:5-8") == [5, 6, 7, 8]
    assert task_set("seeds:4-4") == [4]


def test_hard_range_keeps_the_boards_as_hard_as_eval100s():
    hard = task_set("hard:0-199")
    assert hard == [s for s in range(200) if len(generate_board(s).pieces) >= EVAL_MIN_PIECES]
    assert 50 < len(hard) < 150, "about half the training boards have 5 or more pieces"
    assert task_set_size("hard:0-199") == len(hard)
    assert task_set("hard:0-199", limit=3) == hard[:3]
    assert not is_held_out(hard[-1]), "a hard range of training seeds stays a training set"


def test_hard_range_refuses_what_it_cannot_answer():
    with pytest.raises(ValueError, match=f"at most {HARD_SCAN_MAX}"):
        task_set_size(f"hard:0-{HARD_SCAN_MAX}")
    easy = next(s for s in range(100) if len(generate_board(s).pieces) < EVAL_MIN_PIECES)
    with pytest.raises(ValueError, match="no board with at least 5 pieces"):
        task_set(f"hard:{easy}-{easy}")


@pytest.mark.parametrize("name", ["", "eval", "evalx", "test", "seeds:8-5", "seeds:1", "train ", "hard:9-3",
                                  "hard:5", "hard 0-9"])
def test_bad_names_raise(name):
    with pytest.raises(ValueError):
        task_set(name)


def test_unknown_name_lists_the_valid_ones():
    with pytest.raises(ValueError, match="eval100.*train.*seeds:.*hard:"):
        task_set("nope")


def test_train_and_eval_do_not_overlap(eval100):
    assert not set(TRAIN_SEEDS) & set(eval100)


def test_eval_init_seeds():
    assert EVAL_INIT_SEEDS == (0, 1, 2, 3, 4)


def test_held_out_boards_are_the_top_of_the_training_range_and_the_evaluation_range(eval100):
    assert not any(is_held_out(s) for s in range(900))
    assert all(is_held_out(s) for s in range(900, 1000))
    assert not is_held_out(1000) and not is_held_out(EVAL_SEED_START - 1)  # extra training boards
    assert all(is_held_out(s) for s in eval100)
    assert is_held_out(50, held_out_from=50) and not is_held_out(49, held_out_from=50)


def test_a_seed_range_past_the_largest_board_seed_is_refused() -> None:
    from services.sim_worker.assembly.state import MAX_SEED
    from services.sim_worker.assembly.tasksets import task_set_size

    assert task_set(f"seeds:{MAX_SEED}-{MAX_SEED}") == [MAX_SEED]
    with pytest.raises(ValueError, match="ends past the largest board seed"):
        task_set_size(f"seeds:0-{MAX_SEED + 1}")
