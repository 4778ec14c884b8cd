"""The board generator: determinism, every validity rule over many seeds, the
dependency rule on hand-made grids, and the box decomposition.

The rules are re-checked here with plain loops, independently of the generator's
own (vectorised) checks.
"""

from collections import Counter, deque

import numpy as np
import pytest

from services.common.actions import COLORS
from services.sim_worker.assembly.generator import (
    GENERATOR_VERSION,
    VOXEL_SIZE,
    Board,
    BoardGenerationError,
    dependency_edges,
    find_problems,
    generate_board,
    merge_boxes,
)

N_SEEDS = 300
EMPTY, BASE = 0, 1


@pytest.fixture(scope="module")
def boards() -> list[Board]:
    return [generate_board(seed) for seed in range(N_SEEDS)]


# --------------------------------------------------------------------------- helpers


def columns(grid):
    """(x, y, labels bottom to top) for every column, empty voxels included."""
    for x in range(grid.shape[0]):
        for y in range(grid.shape[1]):
            yield x, y, [int(v) for v in grid[x, y]]


def brute_force_edges(grid) -> set[tuple[int, int]]:
    edges = set()
    for _, _, column in columns(grid):
        for z_low, lower in enumerate(column):
            for upper in column[z_low + 1:]:
                if lower >= 2 and upper >= 2 and lower != upper:
                    edges.add((lower - 2, upper - 2))
    return edges


def is_acyclic(n: int, edges) -> bool:
    state = [0] * n  # 0 new, 1 on stack, 2 done

    def visit(i):
        state[i] = 1
        for p, q in edges:
            if p == i and (state[q] == 1 or (state[q] == 0 and not visit(q))):
                return False
        state[i] = 2
        return True

    return all(state[i] == 2 or visit(i) for i in range(n))


def voxels(grid, label) -> set[tuple[int, int, int]]:
    return {tuple(int(c) for c in v) for v in np.argwhere(grid == label)}


def is_connected(cells: set) -> bool:
    start = next(iter(cells))
    seen, queue = {start}, deque([start])
    while queue:
        x, y, z = queue.popleft()
        for d in ((1, 0, 0), (-1, 0, 0), (0, 1, 0), (0, -1, 0), (0, 0, 1), (0, 0, -1)):
            n = (x + d[0], y + d[1], z + d[2])
            if n in cells and n not in seen:
                seen.add(n)
                queue.append(n)
    return seen == cells


def box_cells(boxes) -> list[tuple[int, int, int]]:
    cells = []
    for lo, hi in boxes:
        cells += [(x, y, z) for x in range(lo[0], hi[0]) for y in range(lo[1], hi[1])
                  for z in range(lo[2], hi[2])]
    return cells


def longest_path(n: int, edges) -> int:
    memo = {}

    def from_node(i):
        if i not in memo:
            memo[i] = 1 + max((from_node(q) for p, q in edges if p == i), default=0)
        return memo[i]

    return max((from_node(i) for i in range(n)), default=0)


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_board():
    a, b = generate_board(12345), generate_board(12345)
    assert a.grid.tobytes() == b.grid.tobytes()
    assert a.pieces == b.pieces and a.edges == b.edges and a.board_color == b.board_color
    assert a == b and hash(a) == hash(b)


def test_different_seeds_differ(boards):
    grids = {b.grid.tobytes() + bytes(b.size) for b in boards[:50]}
    assert len(grids) == 50


def test_non_default_piece_range_is_deterministic_and_respected():
    for seed in range(20):
        board = generate_board(seed, min_pieces=6, max_pieces=8)
        assert 6 <= len(board.pieces) <= 8
        assert board == generate_board(seed, min_pieces=6, max_pieces=8)


def test_grid_is_read_only():
    board = generate_board(3)
    assert board.grid.dtype == np.int8
    with pytest.raises(ValueError):
        board.grid[0, 0, 0] = 5


@pytest.mark.parametrize("kwargs", [dict(seed=-1), dict(seed=1, version=GENERATOR_VERSION + 1),
                                    dict(seed=1, min_pieces=5, max_pieces=4),
                                    dict(seed=1, max_pieces=9), dict(seed=1, min_pieces=0)])
def test_bad_arguments_raise(kwargs):
    with pytest.raises(ValueError):
        generate_board(**kwargs)


def test_generation_error_is_a_value_error():
    assert issubclass(BoardGenerationError, ValueError)


# --------------------------------------------------------------------------- validity


def test_sizes_and_base(boards):
    assert VOXEL_SIZE == 0.01
    for b in boards:
        X, Y, Z = b.size
        assert b.grid.shape == b.size and b.version == GENERATOR_VERSION
        assert 12 <= X <= 20 and 12 <= Y <= 20 and 3 <= b.base_height <= 5
        assert b.grid[:, :, -1].any(), "Z stops at the top of the highest piece"
        below, above = b.grid[:, :, :b.base_height], b.grid[:, :, b.base_height:]
        assert not (below == EMPTY).any(), "the base fills its footprint except the slots"
        assert not (above == BASE).any()
        assert set(np.unique(b.grid)) == set(range(len(b.pieces) + 2))


def test_piece_counts_and_kinds(boards):
    for b in boards:
        kinds = [p.kind for p in b.pieces]
        assert 2 <= len(b.pieces) <= 8
        assert kinds.count("brick") <= 6 and kinds.count("nail") <= 2
        assert kinds == sorted(kinds), "bricks first, then nails"
        assert [p.index for p in b.pieces] == list(range(len(b.pieces)))
        assert [p.label for p in b.pieces] == [i + 2 for i in range(len(b.pieces))]
    counts = Counter(len(b.pieces) for b in boards)
    assert sum(counts[n] for n in (2, 3, 4)) >= 0.3 * len(boards), "small boards for training"
    assert sum(counts[n] for n in (5, 6, 7, 8)) >= 0.3 * len(boards)


def test_edges_are_exactly_the_column_rule_and_acyclic(boards):
    for b in boards:
        assert set(b.edges) == brute_force_edges(b.grid) == dependency_edges(b.grid)
        assert list(b.edges) == sorted(b.edges)
        assert is_acyclic(len(b.pieces), b.edges)
        assert all(p < q for p, q in b.edges), "generation order is an insertion order"


def test_base_never_above_a_piece(boards):
    for b in boards:
        for _, _, column in columns(b.grid):
            base_top = max((z for z, v in enumerate(column) if v == BASE), default=-1)
            piece_bottom = min((z for z, v in enumerate(column) if v >= 2), default=len(column))
            assert base_top < piece_bottom


def test_each_piece_is_sound(boards):
    for b in boards:
        tops = {}
        for x, y, column in columns(b.grid):
            filled = [z for z, v in enumerate(column) if v != EMPTY]
            if filled:
                tops[(x, y)] = column[filled[-1]]
        for piece in b.pieces:
            cells = voxels(b.grid, piece.label)
            assert len(cells) >= 4
            assert is_connected(cells)
            support = [c for c in cells if c[2] == 0 or b.grid[c[0], c[1], c[2] - 1] == BASE]
            assert support, "rests on the bare board"
            cx = sum(c[0] for c in cells) / len(cells)
            cy = sum(c[1] for c in cells) / len(cells)
            assert min(c[0] for c in support) <= cx <= max(c[0] for c in support)
            assert min(c[1] for c in support) <= cy <= max(c[1] for c in support)
            assert piece.label in tops.values(), "an exposed top voxel to grasp"


def test_bricks_and_nails_have_their_shapes(boards):
    lengths = []
    for b in boards:
        prev_top = b.base_height
        for piece in b.pieces:
            cells = voxels(b.grid, piece.label)
            top = max(c[2] for c in cells) + 1
            assert top > prev_top, "each new piece reaches above the stack before it"
            prev_top = top
            assert min(c[2] for c in cells) < b.base_height, "bottom inside the base"
            if piece.kind == "brick":
                width = [max(c[a] for c in cells) - min(c[a] for c in cells) + 1 for a in (0, 1)]
                assert min(width) <= 3, "3 wide (less where notched)"
                lengths.append(max(width))
            else:
                head = {c for c in cells if c[2] == top - 1}
                xs, ys = {c[0] for c in head}, {c[1] for c in head}
                assert len(head) == 9 and len(xs) == len(ys) == 3
                shank = cells - head
                assert {(c[0], c[1]) for c in shank} == {(sorted(xs)[1], sorted(ys)[1])}
                assert len(shank) == top - 1 - min(c[2] for c in shank)
    # Beams at least 5 long, except the rare one a later brick cut short at an end.
    assert sum(length >= 5 for length in lengths) >= 0.97 * len(lengths)


def test_later_pieces_depend_on_earlier_ones(boards):
    # Each piece depends on an earlier one when placed; rarely a later brick takes
    # the voxels that made the dependency.
    later = [(b, piece) for b in boards for piece in b.pieces[1:]]
    dependent = sum(bool(b.predecessors(piece.index)) for b, piece in later)
    assert dependent >= 0.95 * len(later)


def test_every_dependency_goes_from_a_lower_top_to_a_higher_one(boards):
    # What the policy's perception leans on (docs/vlm.md, issue 17): each new brick
    # rises above the stack, so along every path of edges the tops strictly rise, and
    # the piece with the lowest top among those not yet in never waits for another.
    for board in boards:
        top = [piece.bbox_hi[2] for piece in board.pieces]
        assert all(top[p] < top[q] for p, q in board.edges), board.seed
        remaining = set(range(len(board.pieces)))
        while remaining:
            lowest = min(remaining, key=lambda i: (top[i], i))
            assert not board.predecessors(lowest) & remaining, board.seed
            remaining.remove(lowest)


def test_boxes_cover_pieces_and_base_exactly(boards):
    for b in boards[:60]:
        for label, boxes in [(BASE, b.base_boxes)] + [(p.label, p.boxes) for p in b.pieces]:
            cells = box_cells(boxes)
            assert len(cells) == len(set(cells)), "disjoint"
            assert set(cells) == voxels(b.grid, label)
        for piece in b.pieces:
            cells = voxels(b.grid, piece.label)
            assert piece.voxel_count == len(cells)
            assert piece.bbox_lo == tuple(min(c[a] for c in cells) for a in range(3))
            assert piece.bbox_hi == tuple(max(c[a] for c in cells) + 1 for a in range(3))


def test_colours_distinct_and_board_colour_apart(boards):
    for b in boards:
        assert len(set(b.colors)) == len(b.pieces)
        assert b.board_color not in b.colors
        assert set(b.colors) | {b.board_color} <= set(COLORS)
        assert b.colors == tuple(p.color for p in b.pieces)
    assert len({b.board_color for b in boards}) == len(COLORS), "the board colour varies"


def test_graph_helpers(boards):
    for b in boards[:100]:
        n = len(b.pieces)
        assert b.depth() == longest_path(n, b.edges)
        for i in range(n):
            assert b.predecessors(i) == {p for p, q in b.edges if q == i}
            assert b.successors(i) == {q for p, q in b.edges if p == i}
        order = b.insertion_order()
        assert sorted(order) == list(range(n))
        assert all(order.index(p) < order.index(q) for p, q in b.edges)


def test_generator_finds_no_problem_in_its_boards(boards):
    assert all(find_problems(b.grid) == [] for b in boards)


# --------------------------------------------------------------------------- hand-made grids


def test_piece_in_a_notch_depends_on_the_notched_piece():
    # x runs left to right, z upwards, y is 1 deep. p (2) has a notch on top; q (3) sits in it.
    layers = ["2332",   # z = 2
              "2222",   # z = 1
              "1111"]   # z = 0
    grid = np.array([[int(c) for c in row] for row in layers[::-1]], dtype=np.int8).T[:, None, :]
    assert grid.shape == (4, 1, 3)
    assert dependency_edges(grid) == {(0, 1)}


def test_edges_are_not_transitively_closed_but_span_a_column():
    grid = np.zeros((3, 1, 3), dtype=np.int8)
    grid[0, 0, :2] = [2, 3]  # p under q in column 0
    grid[1, 0, 1:] = [3, 4]  # q under r in column 1
    assert dependency_edges(grid) == {(0, 1), (1, 2)}
    grid[2, 0, :] = [2, 3, 4]  # all three in one column: p also under r
    assert dependency_edges(grid) == {(0, 1), (1, 2), (0, 2)}


def test_cycle_is_reported():
    grid = np.zeros((2, 1, 2), dtype=np.int8)
    grid[0, 0] = [2, 3]  # p under q
    grid[1, 0] = [3, 2]  # q under p
    assert dependency_edges(grid) == {(0, 1), (1, 0)}
    assert "dependency cycle" in find_problems(grid)


def test_base_above_a_piece_is_reported():
    grid = np.ones((5, 5, 3), dtype=np.int8)
    grid[1:4, 1:4, 0] = 2  # a piece under the base
    assert "base voxel above a piece voxel" in find_problems(grid)


def test_unsupported_and_split_pieces_are_reported():
    grid = np.zeros((6, 3, 3), dtype=np.int8)
    grid[:, :, 0] = 1
    grid[1:5, 1, 2] = 2  # floats one layer above the base
    grid[0, 0, 1:3] = 3
    grid[5, 2, 1:3] = 3  # two separate parts
    problems = find_problems(grid)
    assert "piece 0 does not rest stably on the bare board" in problems
    assert "piece 1 is not one connected part" in problems


# --------------------------------------------------------------------------- merge_boxes


@pytest.mark.parametrize("seed", range(20))
def test_merge_boxes_covers_mask_exactly(seed):
    rng = np.random.default_rng(seed)
    mask = rng.random((6, 7, 5)) < rng.uniform(0.2, 0.9)
    boxes = merge_boxes(mask)
    cells = box_cells(boxes)
    assert len(cells) == len(set(cells))
    assert set(cells) == {tuple(int(c) for c in v) for v in np.argwhere(mask)}
    assert merge_boxes(mask) == boxes


def test_merge_boxes_simple_shapes():
    assert merge_boxes(np.zeros((3, 3, 3), dtype=bool)) == []
    full = np.zeros((8, 8, 8), dtype=bool)
    full[1:4, 2:7, 3:5] = True
    assert merge_boxes(full) == [((1, 2, 3), (4, 7, 5))]
    notched = full.copy()
    notched[2, 2:7, 4] = False  # a slot across the top: 3 boxes at most
    assert 1 < len(merge_boxes(notched)) <= 3


def test_connectivity_is_six_way():
    grid = np.zeros((3, 3, 3), dtype=np.int8)
    grid[:, :, 0] = 1
    grid[0, 0, 1:3] = 2
    grid[1, 1, 1:3] = 2  # touches the first column only along an edge
    assert "piece 0 is not one connected part" in find_problems(grid)
    grid[1, 0, 2] = 2  # a bridge on top joins them
    assert find_problems(grid) == []
