"""Procedural assembly boards (the paper's appendix "Task generation"), pure numpy.

A board is a voxel grid: 0 empty, 1 the base plate, 2 + i piece i. Bricks are
beams 3 voxels wide that carve their slot out of the base; each new brick reaches
higher than everything before it and crosses an earlier brick, and the voxels where
they meet go to one or the other (notches). Nails are a 1x1 shank through a column that
crosses more than two bricks, under a 3x3 head. Pieces go in straight down, so the
dependency graph is read off the grid column by column (see `dependency_edges`).

Everything is drawn from one `np.random.default_rng` seeded with (version, seed);
a rejected layout is redrawn from the same stream, so a seed always gives the same
board, byte for byte.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.common.actions import COLORS

from .versions import GENERATOR_VERSION, SUPPORTED_GENERATOR_VERSIONS

VOXEL_SIZE: float = 0.01  # metres per voxel

Box = tuple[tuple[int, int, int], tuple[int, int, int]]  # (lo, hi) voxel corners, hi exclusive

EMPTY, BASE, FIRST_PIECE_LABEL = 0, 1, 2
BRICK, NAIL = "brick", "nail"

MAX_BRICKS, MAX_NAILS = 6, 2
MAX_PIECES = MAX_BRICKS + MAX_NAILS

# 1 cm voxels: smaller than the authors' 25-39 so board and table pieces fit a 224 px image.
FOOTPRINT_RANGE = (12, 20)  # voxels per side, inclusive
BASE_HEIGHT_RANGE = (3, 5)  # inclusive
BRICK_WIDTH = 3
MIN_BRICK_LENGTH = 5
# Bricks stay off the outermost ring of the footprint, so the base keeps a rim that
# holds it together as one body however deep the slots go.
RIM = 1
TALL_STEP_PROB = 0.25  # a new brick rises 2 layers above the stack instead of 1
MIN_PIECE_VOXELS = 4
MIN_BRICKS_UNDER_NAIL = 3  # a nail column must cross more than two bricks

# Target piece count. 2-4 are common (training); among boards with >= 5 pieces the
# split is close to the authors' eval set (57 / 35 / 6 / 2 for 5 / 6 / 7 / 8).
PIECE_COUNT_WEIGHTS = {1: 0.05, 2: 0.15, 3: 0.17, 4: 0.18, 5: 0.285, 6: 0.175, 7: 0.03, 8: 0.01}
EXTRA_NAIL_PROB = 0.15  # chance that a nail replaces a brick when the count allows it

# Who gets the critical voxels where a new brick meets an earlier piece.
KEEP, TAKE, SPLIT = "keep", "take", "split"  # earlier keeps them / new takes them / lap joint
ASSIGNMENT_PROBS = {KEEP: 0.4, TAKE: 0.2, SPLIT: 0.4}

MAX_LAYOUT_ATTEMPTS = 200
MAX_PIECE_ATTEMPTS = 30

_HEADROOM = 2 * MAX_BRICKS + MAX_NAILS + 2  # layers above the base the stack may reach


class BoardGenerationError(ValueError):
    """No valid board was found within the bounded number of attempts."""


@dataclass(frozen=True)
class PieceDef:
    index: int  # 0..n-1, generation order
    label: int  # value in Board.grid (index + 2)
    color: str
    kind: str  # "brick" or "nail"
    boxes: tuple[Box, ...]  # disjoint boxes covering exactly this piece's voxels

    @property
    def voxel_count(self) -> int:
        return sum(_box_volume(box) for box in self.boxes)

    @property
    def bbox_lo(self) -> tuple[int, int, int]:
        return tuple(min(lo[a] for lo, _ in self.boxes) for a in range(3))

    @property
    def bbox_hi(self) -> tuple[int, int, int]:
        return tuple(max(hi[a] for _, hi in self.boxes) for a in range(3))


@dataclass(frozen=True, eq=False)
class Board:
    seed: int
    version: int
    size: tuple[int, int, int]  # (X, Y, Z) voxels; Z reaches the top of the highest piece
    grid: np.ndarray  # int8 (X, Y, Z), read-only
    base_height: int
    board_color: str
    base_boxes: tuple[Box, ...]
    pieces: tuple[PieceDef, ...]
    edges: tuple[tuple[int, int], ...]  # (p, q): p must be inserted before q; sorted

    def _key(self):
        return (self.seed, self.version, self.size, self.grid.tobytes(), self.base_height,
                self.board_color, self.base_boxes, self.pieces, self.edges)

    def __eq__(self, other) -> bool:
        return isinstance(other, Board) and self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    @property
    def colors(self) -> tuple[str, ...]:
        return tuple(piece.color for piece in self.pieces)

    def predecessors(self, i: int) -> frozenset[int]:
        return frozenset(p for p, q in self.edges if q == i)

    def successors(self, i: int) -> frozenset[int]:
        return frozenset(q for p, q in self.edges if p == i)

    def insertion_order(self) -> list[int]:
        """One valid order to insert all pieces (smallest index first among the ready)."""
        order = topological_order(len(self.pieces), self.edges)
        assert order is not None, "boards are acyclic by construction"
        return order

    def depth(self) -> int:
        """Number of dependency levels: the longest path, counted in pieces."""
        level = {}
        for i in self.insertion_order():
            level[i] = 1 + max((level[p] for p in self.predecessors(i)), default=0)
        return max(level.values(), default=0)


# --------------------------------------------------------------------------- public API


def generate_board(seed: int, min_pieces: int = 2, max_pieces: int = 8,
                   version: int = GENERATOR_VERSION) -> Board:
    """The board for `seed`; identical arguments always give an identical Board."""
    _check_arguments(seed, min_pieces, max_pieces, version)
    seed = int(seed)
    rng = np.random.default_rng([version, seed])
    n_bricks, n_nails = _sample_piece_plan(rng, min_pieces, max_pieces)
    for _ in range(MAX_LAYOUT_ATTEMPTS):
        layout = _try_layout(rng, n_bricks, n_nails)
        if layout is not None:
            grid = layout.grid[:, :, :layout.max_height].copy()
            edges = dependency_edges(grid)
            if not find_problems(grid, edges):  # a safety net: layouts are checked as built
                return _build_board(rng, seed, version, grid, layout, edges)
    raise BoardGenerationError(
        f"seed {seed}: no valid board with {n_bricks} bricks and {n_nails} nails "
        f"after {MAX_LAYOUT_ATTEMPTS} layouts")


def dependency_edges(grid: np.ndarray) -> set[tuple[int, int]]:
    """{(p, q)}: in some column q has a voxel above a voxel of p (piece indices).

    The physical truth for vertical insertion: were q in first, p could not come down
    past q's voxel. Not transitively closed. A cycle is kept, showing up as both (p, q)
    and (q, p) or a longer loop; `find_problems` flags it.
    """
    extents = _column_extents(grid)
    edges = set()
    for p, (p_present, p_lo, _) in extents.items():
        for q, (q_present, _, q_hi) in extents.items():
            if p != q and np.any(p_present & q_present & (p_lo < q_hi)):
                edges.add((p - FIRST_PIECE_LABEL, q - FIRST_PIECE_LABEL))
    return edges


def topological_order(n: int, edges) -> list[int] | None:
    """Kahn's algorithm, smallest ready index first; None when the edges have a cycle."""
    indegree = [0] * n
    for _, q in edges:
        indegree[q] += 1
    ready = sorted(i for i in range(n) if indegree[i] == 0)
    order = []
    while ready:
        p = ready.pop(0)
        order.append(p)
        for q in sorted(q for pp, q in edges if pp == p):
            indegree[q] -= 1
            if indegree[q] == 0:
                ready.append(q)
        ready.sort()
    return order if len(order) == n else None


def find_problems(grid: np.ndarray, edges=None) -> list[str]:
    """The violated board rules, in words (the first per piece); empty for a valid board.

    `edges` may pass in `dependency_edges(grid)` when it is already known.
    """
    labels = _piece_labels(grid)
    problems = []
    for label in labels:
        problems += _piece_problems(grid, label)
    exposed = _exposed_labels(grid)
    problems += [f"piece {label - FIRST_PIECE_LABEL} has no exposed top voxel" for label in labels
                 if label not in exposed]
    if _base_above_piece(grid):
        problems.append("base voxel above a piece voxel")
    if labels != list(range(FIRST_PIECE_LABEL, FIRST_PIECE_LABEL + len(labels))):
        problems.append("piece labels are not 2..n+1")
    elif topological_order(len(labels), dependency_edges(grid) if edges is None else edges) is None:
        problems.append("dependency cycle")
    return problems


def merge_boxes(mask: np.ndarray) -> list[Box]:
    """Greedy decomposition of a 3-D bool mask into disjoint axis-aligned boxes.

    From the first uncovered voxel (C order) grow a box as far as it stays inside the
    mask, first up z (pieces are mostly columns), then along x, then y. Deterministic;
    on these boards it gives as few boxes as the best of all six growth orders.
    """
    mask = np.asarray(mask, dtype=bool)
    if not mask.any():
        return []
    cells = np.argwhere(mask)
    offset = cells.min(axis=0)
    top = cells.max(axis=0) + 1
    remaining = mask[offset[0]:top[0], offset[1]:top[1], offset[2]:top[2]].copy()
    boxes = []
    while remaining.any():
        start = np.unravel_index(int(np.argmax(remaining)), remaining.shape)
        lo, hi = _grow_box(remaining, start, order=(2, 0, 1))
        remaining[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = False
        boxes.append((tuple(int(c + o) for c, o in zip(lo, offset, strict=True)),
                      tuple(int(c + o) for c, o in zip(hi, offset, strict=True))))
    return boxes


# --------------------------------------------------------------------------- layout


@dataclass
class _Layout:
    grid: np.ndarray  # int8, with headroom above the stack
    base_height: int
    max_height: int  # layers 0..max_height-1 hold voxels
    kinds: list[str]  # per piece, generation order

    @property
    def next_label(self) -> int:
        return FIRST_PIECE_LABEL + len(self.kinds)

    def brick_labels(self) -> list[int]:
        return [FIRST_PIECE_LABEL + i for i, kind in enumerate(self.kinds) if kind == BRICK]


def _check_arguments(seed, min_pieces, max_pieces, version) -> None:
    if version not in SUPPORTED_GENERATOR_VERSIONS:
        raise ValueError(f"unknown generator version {version}; supported: "
                         f"{', '.join(str(v) for v in SUPPORTED_GENERATOR_VERSIONS)}")
    if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
        raise ValueError(f"seed must be a non-negative int, got {seed!r}")
    if not 1 <= min_pieces <= max_pieces <= MAX_PIECES:
        raise ValueError(f"need 1 <= min_pieces <= max_pieces <= {MAX_PIECES}, "
                         f"got {min_pieces}, {max_pieces}")


def _sample_piece_plan(rng, min_pieces: int, max_pieces: int) -> tuple[int, int]:
    """(bricks, nails) for this board: draw the piece count, then how many are nails."""
    counts = np.arange(min_pieces, max_pieces + 1)
    weights = np.array([PIECE_COUNT_WEIGHTS[int(n)] for n in counts])
    n_pieces = int(rng.choice(counts, p=weights / weights.sum()))
    n_nails = max(0, n_pieces - MAX_BRICKS)
    if (n_nails < MAX_NAILS and n_pieces - n_nails - 1 >= MIN_BRICKS_UNDER_NAIL
            and rng.random() < EXTRA_NAIL_PROB):
        n_nails += 1
    return n_pieces - n_nails, n_nails


def _try_layout(rng, n_bricks: int, n_nails: int) -> _Layout | None:
    """One attempt at a full layout; None if some piece found no valid place."""
    size_x, size_y = (int(rng.integers(FOOTPRINT_RANGE[0], FOOTPRINT_RANGE[1] + 1))
                      for _ in range(2))
    base_height = int(rng.integers(BASE_HEIGHT_RANGE[0], BASE_HEIGHT_RANGE[1] + 1))
    grid = np.zeros((size_x, size_y, base_height + _HEADROOM), dtype=np.int8)
    grid[:, :, :base_height] = BASE
    layout = _Layout(grid, base_height, base_height, [])
    for kind, count, place in ((BRICK, n_bricks, _place_brick), (NAIL, n_nails, _place_nail)):
        for _ in range(count):
            if not place(rng, layout):
                return None
            layout.kinds.append(kind)
    return layout


def _place_brick(rng, layout: _Layout) -> bool:
    for _ in range(MAX_PIECE_ATTEMPTS):
        candidate = _brick_candidate(rng, layout)
        if candidate is not None:
            layout.grid, layout.max_height = candidate
            return True
    return False


def _brick_candidate(rng, layout: _Layout):
    """(new grid, new max height) for one random brick, or None if it breaks a rule."""
    label = layout.next_label
    xs, ys = _brick_footprint(rng, layout)
    bottom = int(rng.integers(0, layout.base_height))  # inside the base: rests on base/table
    top = layout.max_height + (2 if rng.random() < TALL_STEP_PROB else 1)
    region = layout.grid[xs, ys, bottom:top]
    crossed = [int(p) for p in np.unique(region[region >= FIRST_PIECE_LABEL])]
    if label > FIRST_PIECE_LABEL and not crossed:
        return None  # every brick after the first must cross an earlier one

    kept = np.zeros(region.shape, dtype=bool)
    for piece in crossed:
        kept |= _voxels_kept_by_earlier(rng, region == piece)
    # In each column the new brick starts just above what the earlier pieces keep,
    # so it is topmost everywhere: a piece both above and below it would be a cycle.
    z = np.arange(region.shape[2])
    first_free = np.where(kept.any(axis=2), np.argmax(kept * (z + 1), axis=2) + 1, 0)
    new_voxels = z >= first_free[..., None]

    grid = layout.grid.copy()
    grid[xs, ys, bottom:top][new_voxels] = label
    changed = [p for p in crossed if np.any(region[new_voxels] == p)]
    if label > FIRST_PIECE_LABEL and not _has_piece_below(grid, xs, ys, label):
        return None  # the crossing must make it depend on an earlier piece
    # The new brick is connected by construction (every column reaches its full top
    # layer), so only its support needs checking; earlier pieces it cut need it all.
    if not _is_supported_and_stable(grid, grid == label):
        return None
    if not _layout_still_valid(grid, label, changed):
        return None
    return grid, top


def _brick_footprint(rng, layout: _Layout) -> tuple[slice, slice]:
    """A 3-wide beam along x or y, covering one column of an earlier brick (if any)."""
    size = layout.grid.shape[:2]
    axis = int(rng.integers(2))
    length = int(rng.integers(MIN_BRICK_LENGTH, size[axis] - 2 * RIM + 1))
    extent = (length, BRICK_WIDTH) if axis == 0 else (BRICK_WIDTH, length)
    anchor = _anchor_column(rng, layout)
    slices = []
    for a in range(2):
        first = max(RIM, anchor[a] - extent[a] + 1)
        last = min(anchor[a], size[a] - RIM - extent[a])
        start = int(rng.integers(first, last + 1))
        slices.append(slice(start, start + extent[a]))
    return slices[0], slices[1]


def _anchor_column(rng, layout: _Layout) -> tuple[int, int]:
    """A column the new brick must cover: one of a random earlier brick's columns."""
    bricks = layout.brick_labels()
    if not bricks:
        size = layout.grid.shape[:2]
        return tuple(int(rng.integers(RIM, size[a] - RIM)) for a in range(2))
    target = bricks[int(rng.integers(len(bricks)))]
    columns = np.argwhere((layout.grid == target).any(axis=2))
    x, y = columns[int(rng.integers(len(columns)))]
    return int(x), int(y)


def _voxels_kept_by_earlier(rng, critical: np.ndarray) -> np.ndarray:
    """Which critical voxels of one earlier piece it keeps (the rest go to the new brick)."""
    choice = _draw(rng, ASSIGNMENT_PROBS)
    layers = np.flatnonzero(critical.any(axis=(0, 1)))
    if choice == SPLIT and layers[-1] > layers[0]:
        cut = int(rng.integers(layers[0] + 1, layers[-1] + 1))  # lap joint at this layer
        return critical & (np.arange(critical.shape[2]) < cut)
    return critical if choice in (KEEP, SPLIT) else np.zeros_like(critical)


def _draw(rng, probabilities: dict):
    """One key of `probabilities`, drawn with those weights."""
    u, total = rng.random(), 0.0
    for key, probability in probabilities.items():
        total += probability
        if u < total:
            return key
    return key


def _place_nail(rng, layout: _Layout) -> bool:
    columns = _nail_columns(layout)
    if len(columns) == 0:
        return False
    for _ in range(MAX_PIECE_ATTEMPTS):
        x, y = (int(c) for c in columns[int(rng.integers(len(columns)))])
        candidate = _nail_candidate(rng, layout, x, y)
        if candidate is not None:
            layout.grid, layout.max_height = candidate
            return True
    return False


def _nail_columns(layout: _Layout) -> np.ndarray:
    """Columns crossing more than two bricks (bricks avoid the rim, so the head fits)."""
    crossings = sum((layout.grid == b).any(axis=2).astype(int) for b in layout.brick_labels())
    return np.argwhere(np.asarray(crossings) >= MIN_BRICKS_UNDER_NAIL)


def _nail_candidate(rng, layout: _Layout, x: int, y: int):
    """Shank from the lowest piece in the column (or deeper, into the base) up to a 3x3
    head one layer above the stack. The nail overwrites whatever it passes through."""
    label = layout.next_label
    lowest = int(np.flatnonzero(layout.grid[x, y] >= FIRST_PIECE_LABEL)[0])
    shank_bottom = lowest if rng.random() < 0.5 else int(rng.integers(0, lowest + 1))
    head = layout.max_height
    grid = layout.grid.copy()
    changed = [int(p) for p in np.unique(grid[x, y, shank_bottom:head]) if p >= FIRST_PIECE_LABEL]
    grid[x, y, shank_bottom:head] = label
    grid[x - 1:x + 2, y - 1:y + 2, head] = label
    if not _layout_still_valid(grid, label, [label] + changed):
        return None
    return grid, head + 1


def _has_piece_below(grid, xs: slice, ys: slice, label: int) -> bool:
    columns = grid[xs, ys, :]
    return bool(np.any((columns >= FIRST_PIECE_LABEL) & (columns != label)))


def _layout_still_valid(grid, new_label: int, touched: list[int]) -> bool:
    """Rules a new piece can break: exposure of every piece, the touched pieces' own rules."""
    if not set(range(FIRST_PIECE_LABEL, new_label + 1)) <= _exposed_labels(grid):
        return False
    return not any(_piece_problems(grid, label) for label in touched)


def _build_board(rng, seed: int, version: int, grid: np.ndarray, layout: _Layout,
                 edges: set[tuple[int, int]]) -> Board:
    palette = [COLORS[i] for i in rng.permutation(len(COLORS))]
    pieces = tuple(
        PieceDef(index=i, label=FIRST_PIECE_LABEL + i, color=palette[1 + i], kind=kind,
                 boxes=tuple(merge_boxes(grid == FIRST_PIECE_LABEL + i)))
        for i, kind in enumerate(layout.kinds))
    grid.setflags(write=False)
    return Board(seed=seed, version=version, size=tuple(int(s) for s in grid.shape), grid=grid,
                 base_height=layout.base_height, board_color=palette[0],
                 base_boxes=tuple(merge_boxes(grid == BASE)), pieces=pieces,
                 edges=tuple(sorted(edges)))


# --------------------------------------------------------------------------- grid rules


def _piece_labels(grid) -> list[int]:
    return [int(v) for v in np.unique(grid) if v >= FIRST_PIECE_LABEL]


def _piece_problems(grid, label: int) -> list[str]:
    """One piece's own rules (the first that fails): size, stable support, one 6-connected part."""
    mask = grid == label
    name = f"piece {label - FIRST_PIECE_LABEL}"
    if mask.sum() < MIN_PIECE_VOXELS:
        return [f"{name} has fewer than {MIN_PIECE_VOXELS} voxels"]
    if not _is_supported_and_stable(grid, mask):
        return [f"{name} does not rest stably on the bare board"]
    if not _is_connected(mask):
        return [f"{name} is not one connected part"]
    return []


def _is_connected(mask: np.ndarray) -> bool:
    """6-connectivity, via union-find over the vertical runs of the mask.

    Runs along z are connected inside; two runs in neighbouring columns touch where
    both are present at the same height. Pieces have few runs, so this is quick.
    """
    runs = _vertical_run_ids(mask)
    n_runs = int(runs.max())
    parent = list(range(n_runs + 1))

    def root(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for lower, upper in ((runs[:-1], runs[1:]), (runs[:, :-1], runs[:, 1:])):
        touching = (lower > 0) & (upper > 0)
        codes = np.unique(lower[touching].astype(np.int64) * (n_runs + 1) + upper[touching])
        for a, b in zip((codes // (n_runs + 1)).tolist(), (codes % (n_runs + 1)).tolist(), strict=True):
            parent[root(a)] = root(b)
    return n_runs > 0 and len({root(i) for i in range(1, n_runs + 1)}) == 1


def _vertical_run_ids(mask: np.ndarray) -> np.ndarray:
    """Each maximal run of True along z gets its own id > 0; False gets 0."""
    starts = mask.copy()
    starts[..., 1:] &= ~mask[..., :-1]
    return np.cumsum(starts.ravel()).reshape(mask.shape) * mask  # z is the fastest axis


def _is_supported_and_stable(grid, mask: np.ndarray) -> bool:
    """Inserted alone it rests on base or table, its xy centre of mass over that support."""
    cells = np.argwhere(mask)
    x, y, z = cells.T
    on_support = (z == 0) | (grid[x, y, np.maximum(z - 1, 0)] == BASE)  # table or base below
    if not on_support.any():
        return False
    support, centre = cells[on_support, :2], cells[:, :2].mean(axis=0)
    return bool(np.all(support.min(axis=0) <= centre) and np.all(centre <= support.max(axis=0)))


def _exposed_labels(grid) -> set[int]:
    """Labels that are the top voxel of some column (graspable from above)."""
    occupied = grid != EMPTY
    top = grid.shape[2] - 1 - np.argmax(occupied[:, :, ::-1], axis=2)
    top_labels = np.take_along_axis(grid, top[..., None], axis=2)[..., 0]
    return {int(v) for v in np.unique(top_labels[occupied.any(axis=2)])}


def _base_above_piece(grid) -> bool:
    base = grid == BASE
    pieces = grid >= FIRST_PIECE_LABEL
    z_size = grid.shape[2]
    base_top = np.where(base.any(axis=2), z_size - 1 - np.argmax(base[:, :, ::-1], axis=2), -1)
    piece_bottom = np.where(pieces.any(axis=2), np.argmax(pieces, axis=2), z_size)
    return bool(np.any(base_top > piece_bottom))


def _column_extents(grid) -> dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """label -> (present, lowest z, highest z) per column, for every piece label."""
    z_size = grid.shape[2]
    extents = {}
    for label in _piece_labels(grid):
        mask = grid == label
        lowest = np.argmax(mask, axis=2)
        highest = z_size - 1 - np.argmax(mask[:, :, ::-1], axis=2)
        extents[label] = (mask.any(axis=2), lowest, highest)
    return extents


def _grow_box(remaining: np.ndarray, start, order) -> Box:
    """Grow a box from `start` along each axis in `order` while it stays all True."""
    lo, hi = list(start), [c + 1 for c in start]
    for axis in order:
        beyond = [slice(lo[a], hi[a]) for a in range(3)]
        beyond[axis] = slice(hi[axis], None)
        others = tuple(a for a in range(3) if a != axis)
        full = remaining[tuple(beyond)].all(axis=others)  # per layer beyond the box
        hi[axis] += len(full) if full.all() else int(np.argmin(full))
    return tuple(lo), tuple(hi)


def _box_volume(box: Box) -> int:
    lo, hi = box
    return (hi[0] - lo[0]) * (hi[1] - lo[1]) * (hi[2] - lo[2])
