"""MJCF for one board: table, board (a mocap body, so its pose is part of the state),
free pieces made of merged boxes, a mocap parallel-jaw gripper, a black fixture and
one fixed observation camera.

Pure geometry and XML; compiling and stepping live in ``env.py``.
"""

from __future__ import annotations

from dataclasses import dataclass
from xml.sax.saxutils import quoteattr

import numpy as np

from .generator import VOXEL_SIZE, Board, Box

# Side clearance per piece face that meets another body (REFERENCE: 2 mm per side
# inserts reliably with +-1 mm / 1 degree misalignment).
CLEARANCE = 0.002
MAX_RENDER_SIZE = 1024

RGB: dict[str, tuple[float, float, float]] = {
    "blue": (0.10, 0.30, 0.90),
    "orange": (1.00, 0.50, 0.00),
    "green": (0.05, 0.65, 0.15),
    "red": (0.90, 0.05, 0.05),
    "purple": (0.55, 0.15, 0.80),
    "brown": (0.45, 0.26, 0.10),
    "pink": (1.00, 0.50, 0.78),
    "gray": (0.50, 0.50, 0.50),
    "yellow": (1.00, 0.90, 0.05),
}
TABLE_RGB = (0.82, 0.80, 0.74)
FIXTURE_RGB = (0.02, 0.02, 0.02)

# Workspace (metres, table top at z = 0). The board sits at the back, pieces in front
# and beside it, the fixture in the front-right corner.
BOARD_CENTER = np.array([0.0, 0.09])
TABLE_HALF = np.array([0.34, 0.27])
FIXTURE_POS = np.array([0.25, -0.19])
FIXTURE_HALF = np.array([0.065, 0.065, 0.015])
GRIPPER_HOME = np.array([-0.36, 0.30, 0.25])  # parked behind the table's left corner
GRIPPER_OPEN = 0.08

CAMERA_POS = (0.0, -0.50, 0.62)
CAMERA_TARGET = (0.0, -0.01, 0.0)
CAMERA_FOVY = 54.0

PHYSICS_OPTIONS = dict(timestep=0.002, integrator="implicitfast", solver="Newton", iterations=50)
CONTACT_SOLREF = "0.004 1"
CONTACT_SOLIMP = "0.95 0.99 0.0005 0.5 2"


@dataclass(frozen=True)
class PieceGeometry:
    """One piece in its own frame: origin at the centre of its voxel bounding box."""

    index: int
    color: str
    kind: str
    box_centers: np.ndarray  # (k, 3) in the piece frame
    box_halves: np.ndarray  # (k, 3) half sizes after clearance
    origin_in_board: np.ndarray  # (3,) piece frame origin in the board frame at the goal
    half_extent: np.ndarray  # (3,) half size of the voxel bounding box
    symmetric_yaws: tuple[float, ...]  # yaw turns that map the piece onto itself

    @property
    def long_axis(self) -> int:
        """0 if the piece is longer along its x axis, else 1 (it lies down about this axis)."""
        return 0 if self.half_extent[0] >= self.half_extent[1] else 1

    @property
    def footprint_radius(self) -> float:
        """Radius of a circle that holds the piece's footprint upright or lying."""
        hx, hy, hz = self.half_extent
        return float(np.hypot(max(hx, hy), max(hx, hy, hz)))


def voxel_to_board(board: Board, corner: np.ndarray) -> np.ndarray:
    """Board-frame coordinates (metres) of a voxel grid corner; origin at the
    footprint centre on the table."""
    nx, ny, _ = board.size
    return np.array([(corner[0] - nx / 2) * VOXEL_SIZE, (corner[1] - ny / 2) * VOXEL_SIZE, corner[2] * VOXEL_SIZE])


def _face_is_internal(grid: np.ndarray, label: int, box: Box, axis: int, side: int) -> bool:
    """True when every voxel just outside this face belongs to the same piece."""
    lo, hi = np.array(box[0]), np.array(box[1])
    layer = lo[axis] - 1 if side < 0 else hi[axis]
    if layer < 0 or layer >= grid.shape[axis]:
        return False
    index = [slice(lo[a], hi[a]) for a in range(3)]
    index[axis] = slice(layer, layer + 1)
    return bool(np.all(grid[tuple(index)] == label))


def _symmetric_yaws(board: Board, label: int, lo: np.ndarray, hi: np.ndarray) -> tuple[float, ...]:
    """Yaw turns (about the bounding-box centre) that leave the voxel set unchanged, so a
    piece inserted turned by one of them is as good as the goal."""
    voxels = board.grid[lo[0] : hi[0], lo[1] : hi[1], lo[2] : hi[2]] == label
    yaws = [0.0]
    if np.array_equal(voxels, np.rot90(voxels, 2, axes=(0, 1))):
        yaws.append(np.pi)
    if voxels.shape[0] == voxels.shape[1]:
        quarter = np.rot90(voxels, 1, axes=(0, 1))
        if np.array_equal(voxels, quarter):
            yaws += [np.pi / 2, -np.pi / 2]
    return tuple(yaws)


def piece_geometries(board: Board) -> list[PieceGeometry]:
    geometries = []
    for piece in board.pieces:
        boxes = np.array([[box[0], box[1]] for box in piece.boxes], dtype=float)
        lo, hi = boxes[:, 0].min(axis=0), boxes[:, 1].max(axis=0)
        origin = voxel_to_board(board, (lo + hi) / 2)
        centers, halves = [], []
        for box in piece.boxes:
            blo = voxel_to_board(board, np.array(box[0], dtype=float))
            bhi = voxel_to_board(board, np.array(box[1], dtype=float))
            for axis in (0, 1):  # only side faces shrink; tops and bottoms stay exact
                if not _face_is_internal(board.grid, piece.label, box, axis, -1):
                    blo[axis] += CLEARANCE
                if not _face_is_internal(board.grid, piece.label, box, axis, +1):
                    bhi[axis] -= CLEARANCE
            centers.append((blo + bhi) / 2 - origin)
            halves.append((bhi - blo) / 2)
        geometries.append(
            PieceGeometry(
                index=piece.index,
                color=piece.color,
                kind=piece.kind,
                box_centers=np.array(centers),
                box_halves=np.array(halves),
                origin_in_board=origin,
                half_extent=(hi - lo) * VOXEL_SIZE / 2,
                symmetric_yaws=_symmetric_yaws(board, piece.label, lo.astype(int), hi.astype(int)),
            )
        )
    return geometries


def _fmt(values) -> str:
    return " ".join(f"{float(v):.6g}" for v in np.ravel(values))


def _rgba(rgb: tuple[float, float, float]) -> str:
    return _fmt((*rgb, 1.0))


def build_scene_xml(board: Board, geometries: list[PieceGeometry]) -> str:
    """The MJCF of a board's scene. Deterministic: the same board gives the same text."""
    board_geoms = []
    for lo, hi in board.base_boxes:
        blo = voxel_to_board(board, np.array(lo, dtype=float))
        bhi = voxel_to_board(board, np.array(hi, dtype=float))
        board_geoms.append(
            f'<geom type="box" pos="{_fmt((blo + bhi) / 2)}" size="{_fmt((bhi - blo) / 2)}" '
            f'rgba="{_rgba(RGB[board.board_color])}" class="solid"/>'
        )
    piece_bodies = []
    for g in geometries:
        geoms = "".join(
            f'<geom type="box" pos="{_fmt(c)}" size="{_fmt(h)}" rgba="{_rgba(RGB[g.color])}" class="solid"/>'
            for c, h in zip(g.box_centers, g.box_halves, strict=True)
        )
        # Parked far away until reset places it; the pose comes from the state.
        piece_bodies.append(
            f'<body name="piece{g.index}" pos="{_fmt((2 + g.index, 2, 0.1))}">'
            f'<freejoint name="piece{g.index}_joint"/>{geoms}</body>'
        )
    welds = "".join(
        f'<weld name="grasp{g.index}" body1="gripper" body2="piece{g.index}" active="false" '
        f'solref="{CONTACT_SOLREF}" solimp="{CONTACT_SOLIMP}"/>'
        for g in geometries
    )
    opts = " ".join(f"{k}={quoteattr(str(v))}" for k, v in PHYSICS_OPTIONS.items())
    finger = 'type="box" size="0.006 0.012 0.03" pos="0 0 0.03" rgba="0.25 0.25 0.28 1" class="visual"'
    return f"""<mujoco model="assembly_{board.seed}">
  <compiler angle="radian" autolimits="true"/>
  <option {opts} cone="pyramidal"><flag warmstart="enable"/></option>
  <visual>
    <global offwidth="{MAX_RENDER_SIZE}" offheight="{MAX_RENDER_SIZE}"/>
    <quality shadowsize="0"/>
    <headlight ambient="0.3 0.3 0.3" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
  </visual>
  <default>
    <default class="solid">
      <geom condim="3" friction="0.5 0.005 0.0001" solref="{CONTACT_SOLREF}" solimp="{CONTACT_SOLIMP}"
            margin="0" gap="0" density="700"/>
    </default>
    <default class="visual"><geom contype="0" conaffinity="0" group="1" mass="0"/></default>
  </default>
  <worldbody>
    <light name="sun" directional="true" pos="0 -0.3 1.5" dir="0.1 0.3 -1" castshadow="false"
           diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
    <geom name="table" type="plane" size="2 2 0.05" rgba="{_rgba(TABLE_RGB)}" class="solid"/>
    <geom name="fixture" type="box" pos="{_fmt((*FIXTURE_POS, FIXTURE_HALF[2]))}" size="{_fmt(FIXTURE_HALF)}"
          rgba="{_rgba(FIXTURE_RGB)}" class="solid"/>
    <camera name="observer" mode="fixed" pos="{_fmt(CAMERA_POS)}" fovy="{CAMERA_FOVY}"
            xyaxes="{_fmt(camera_xyaxes())}"/>
    <body name="board" mocap="true" pos="{_fmt((*BOARD_CENTER, 0))}">{"".join(board_geoms)}</body>
    <body name="gripper" mocap="true" pos="0 0 0.4">
      <geom type="box" size="0.012 0.035 0.01" pos="0 0 0.07" rgba="0.25 0.25 0.28 1" class="visual"/>
      <geom type="cylinder" size="0.008 0.08" pos="0 0 0.16" rgba="0.35 0.35 0.38 1" class="visual"/>
    </body>
    <body name="finger_left" mocap="true" pos="0 0.03 0.4"><geom {finger}/></body>
    <body name="finger_right" mocap="true" pos="0 -0.03 0.4"><geom {finger}/></body>
    {"".join(piece_bodies)}
  </worldbody>
  <equality>{welds}</equality>
</mujoco>
"""


def camera_xyaxes() -> np.ndarray:
    """Camera axes looking from CAMERA_POS at CAMERA_TARGET with the table's x to the right."""
    forward = np.subtract(CAMERA_TARGET, CAMERA_POS)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, (0.0, 0.0, 1.0))
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return np.concatenate([right, up])
