"""The assembly environment: one compiled MuJoCo scene per task, driven as a pure
function of (task, state token, action).

``AssemblyEnv`` holds the compiled model, a scratch ``MjData`` and the renderers for
one board; every public call starts from a state token and returns a new one, so the
object keeps no episode between calls and can be cached and shared.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco  # noqa: E402  (the GL backend must be chosen before the import)

from services.common.actions import Action  # noqa: E402

from . import expert as expert_mod  # noqa: E402
from . import primitives  # noqa: E402
from .generator import Board, generate_board  # noqa: E402
from .geometry import (  # noqa: E402
    obb_overlap,
    quat_angle,
    quat_conj,
    quat_from_axis_angle,
    quat_from_yaw,
    quat_mul,
    quat_to_mat,
)
from .primitives import Outcome  # noqa: E402  (what apply returns)
from .scene import (  # noqa: E402
    BOARD_CENTER,
    FIXTURE_HALF,
    FIXTURE_POS,
    GRIPPER_HOME,
    GRIPPER_OPEN,
    MAX_RENDER_SIZE,
    TABLE_HALF,
    PieceGeometry,
    build_scene_xml,
    piece_geometries,
)
from .state import EnvState, StateTokenError, decode_state, encode_state  # noqa: E402

STATE_KIND = mujoco.mjtState.mjSTATE_INTEGRATION

# Goal tolerance (REFERENCE: within 5 mm and aligned); the z band is tight because a
# piece resting on something it should not is off by a whole voxel.
GOAL_XY_TOL = 0.004
GOAL_Z_TOL = 0.0025
GOAL_ANGLE_TOL = 0.05
UPRIGHT_COS = 0.9


@dataclass(frozen=True)
class TaskConfig:
    """The board and its physics options; the same config always builds the same scene."""

    seed: int
    min_pieces: int = 2
    max_pieces: int = 8
    failure_rate: float = 0.0
    generator_version: int = 1

    @property
    def fingerprint(self) -> str:
        text = f"v{self.generator_version}:{self.seed}:{self.min_pieces}:{self.max_pieces}:{self.failure_rate!r}"
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass
class PieceFacts:
    """What the expert needs to know of one piece (privileged state)."""

    at_goal: bool
    upright: bool
    held: bool
    misplaced: bool  # in the board area but not at its goal (only after failures)


class AssemblyEnv:
    def __init__(self, task: TaskConfig):
        self.task = task
        self.board: Board = generate_board(
            task.seed, min_pieces=task.min_pieces, max_pieces=task.max_pieces, version=task.generator_version
        )
        self.pieces: list[PieceGeometry] = piece_geometries(self.board)
        self.colors: list[str] = [p.color for p in self.pieces]
        self.xml = build_scene_xml(self.board, self.pieces)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        self.data = mujoco.MjData(self.model)
        self.n = len(self.pieces)
        m = self.model
        self._board_mocap = m.body_mocapid[m.body("board").id]
        self._gripper_mocap = m.body_mocapid[m.body("gripper").id]
        self._finger_mocaps = (m.body_mocapid[m.body("finger_left").id], m.body_mocapid[m.body("finger_right").id])
        self._qpos_adr = [m.jnt_qposadr[m.joint(f"piece{i}_joint").id] for i in range(self.n)]
        self._qvel_adr = [m.jnt_dofadr[m.joint(f"piece{i}_joint").id] for i in range(self.n)]
        self._weld_ids = [m.equality(f"grasp{i}").id for i in range(self.n)]
        self._corners = [_box_corners(p) for p in self.pieces]
        self._predecessors = [self.board.predecessors(i) for i in range(self.n)]
        self._successors = [self.board.successors(i) for i in range(self.n)]
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.state = EnvState(task.fingerprint, np.zeros(0), np.zeros((self.n, 7)), np.zeros((self.n, 3)))
        self.rng = np.random.default_rng(0)

    # ------------------------------------------------------------------ state I/O
    def load(self, token: bytes) -> None:
        """Set the scratch data to the state in ``token`` (raises StateTokenError)."""
        state = decode_state(token, self.task.fingerprint)
        size = mujoco.mj_stateSize(self.model, STATE_KIND)
        if state.physics.shape != (size,) or state.welds.shape != (self.n, 7) or state.homes.shape != (self.n, 3):
            raise StateTokenError(
                f"state token does not fit this task's scene: expected {size} physics values and {self.n} pieces, "
                f"got {state.physics.shape[0]} values and {state.welds.shape[0]} pieces"
            )
        if not -1 <= state.held < self.n:
            raise StateTokenError(f"state token holds piece {state.held}, but the board has {self.n} pieces")
        self.state = state
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_setState(self.model, self.data, state.physics, STATE_KIND)
        for i, weld in enumerate(self._weld_ids):
            self.model.eq_data[weld, 3:10] = state.welds[i]
        self.rng = np.random.default_rng()
        self.rng.bit_generator.state = state.rng
        self.refresh()

    def token(self) -> bytes:
        physics = np.empty(mujoco.mj_stateSize(self.model, STATE_KIND))
        mujoco.mj_getState(self.model, self.data, physics, STATE_KIND)
        self.state.physics = physics
        self.state.welds = np.array([self.model.eq_data[w, 3:10] for w in self._weld_ids])
        self.state.rng = self.rng.bit_generator.state
        return encode_state(self.state)

    # ------------------------------------------------------------------ episodes
    def reset(self, init_seed: int, image_size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """Random board pose and table spots, goal image fully assembled, then 1..n-1
        pieces moved back to the table (half of them lying on their side). Returns
        (goal image, current image); the new state is ``self.token()``."""
        rng = np.random.default_rng(np.random.SeedSequence([self.task.seed, init_seed, 1]))
        d = self.data
        board_xy, board_yaw = self._pose_board(rng)
        lying = rng.random(self.n) < 0.5
        lying_sign = rng.choice([-1.0, 1.0], size=self.n)
        homes = self._sample_homes(rng, board_xy, board_yaw)
        self.state = EnvState(self.task.fingerprint, np.zeros(0), np.zeros((self.n, 7)), homes, init_seed=init_seed)
        self.state.gripper_open = GRIPPER_OPEN
        self.set_gripper(GRIPPER_HOME, np.array([1.0, 0, 0, 0]))
        for i in range(self.n):
            self._place_at_goal(i)
        self.refresh()
        goal_image = self.render(image_size)
        removed = rng.choice(self.n, size=int(rng.integers(1, self.n)), replace=False)
        for i in sorted(int(j) for j in removed):
            self._place_on_table(i, homes[i], lying[i], lying_sign[i])
        d.qvel[:] = 0
        self.step_physics(100)  # settle
        self.rng = np.random.default_rng(np.random.SeedSequence([self.task.seed, init_seed, 2]))
        self.refresh()
        return goal_image, self.render(image_size)

    def render_goal(self, init_seed: int, image_size: tuple[int, int]) -> np.ndarray:
        """The goal image ``reset(init_seed, image_size)`` returns (the same board pose,
        every piece in place), without laying out the table or settling: a goal frame
        for a tenth of a reset's cost once the renderer exists. Leaves the scratch data
        in that goal state (no episode: load a token before stepping)."""
        rng = np.random.default_rng(np.random.SeedSequence([self.task.seed, init_seed, 1]))
        self._pose_board(rng)
        self.set_gripper(GRIPPER_HOME, np.array([1.0, 0, 0, 0]), GRIPPER_OPEN)
        for i in range(self.n):
            self._place_at_goal(i)
        return self.render(image_size)

    def _pose_board(self, rng) -> tuple[np.ndarray, float]:
        """Reset the scratch data and welds, then draw the board's pose (the first draws
        of an episode's layout): (xy, yaw)."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        for weld in self._weld_ids:
            m.eq_data[weld, 3:10] = (0, 0, 0, 1, 0, 0, 0)
        board_xy = BOARD_CENTER + rng.uniform(-0.02, 0.02, size=2)
        board_yaw = float(rng.uniform(-np.pi / 9, np.pi / 9))
        d.mocap_pos[self._board_mocap] = (*board_xy, 0.0)
        d.mocap_quat[self._board_mocap] = quat_from_yaw(board_yaw)
        return board_xy, board_yaw

    def _sample_homes(self, rng, board_xy, board_yaw) -> np.ndarray:
        """Non-overlapping table spots (x, y, yaw) for every piece, clear of the board
        and the fixture: largest pieces first, the whole layout redrawn if one does
        not fit."""
        nx, ny, _ = self.board.size
        fixed = [
            (board_xy, np.array([nx, ny]) * 0.005 + 0.015, board_yaw),
            (FIXTURE_POS, FIXTURE_HALF[:2] + 0.015, 0.0),
        ]
        halves = []
        for piece in self.pieces:
            # A footprint that holds the piece upright or lying, as it may be either later.
            hx, hy, hz = piece.half_extent
            halves.append(np.array([hx, max(hy, hz)] if piece.long_axis == 0 else [max(hx, hz), hy]) + 0.008)
        order = sorted(range(self.n), key=lambda i: -float(np.prod(halves[i])))
        for _layout in range(50):
            obstacles, homes = list(fixed), np.zeros((self.n, 3))
            for i in order:
                half = halves[i]
                for _attempt in range(200):
                    yaw = float(rng.uniform(-np.pi, np.pi))
                    c, s = abs(np.cos(yaw)), abs(np.sin(yaw))
                    extent = np.array([c * half[0] + s * half[1], s * half[0] + c * half[1]])
                    if np.any(extent >= TABLE_HALF):
                        continue
                    xy = rng.uniform(-TABLE_HALF + extent, TABLE_HALF - extent)
                    if all(not obb_overlap(xy, half, yaw, c2, h2, a2) for c2, h2, a2 in obstacles):
                        obstacles.append((xy, half, yaw))
                        homes[i] = (*xy, yaw)
                        break
                else:
                    break  # this layout is stuck: draw a new one
            else:
                return homes
        raise RuntimeError(f"no free table layout for the {self.n} pieces of board {self.task.seed}")

    # ------------------------------------------------------------------ poses
    def board_pose(self) -> tuple[np.ndarray, np.ndarray]:
        return self.data.mocap_pos[self._board_mocap].copy(), self.data.mocap_quat[self._board_mocap].copy()

    def goal_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        pos, quat = self.board_pose()
        return pos + quat_to_mat(quat) @ self.pieces[i].origin_in_board, quat

    def piece_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        adr = self._qpos_adr[i]
        q = self.data.qpos[adr : adr + 7]
        return q[:3].copy(), q[3:7] / np.linalg.norm(q[3:7])

    def set_piece_pose(self, i: int, pos: np.ndarray, quat: np.ndarray) -> None:
        adr, vadr = self._qpos_adr[i], self._qvel_adr[i]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = quat
        self.data.qvel[vadr : vadr + 6] = 0

    def piece_corners(self, i: int, pos=None, quat=None) -> np.ndarray:
        if pos is None:
            pos, quat = self.piece_pose(i)
        return pos + self._corners[i] @ quat_to_mat(quat).T

    def _place_at_goal(self, i: int) -> None:
        self.set_piece_pose(i, *self.goal_pose(i))

    def _place_on_table(self, i: int, home: np.ndarray, lying: bool, sign: float) -> None:
        quat = self.table_quat(i, home[2], lying, sign)
        z = -self.piece_corners(i, np.zeros(3), quat)[:, 2].min() + 0.0005
        self.set_piece_pose(i, np.array([home[0], home[1], z]), quat)

    def table_quat(self, i: int, yaw: float, lying: bool, sign: float = 1.0) -> np.ndarray:
        q = quat_from_yaw(yaw)
        if lying:
            axis = np.eye(3)[self.pieces[i].long_axis]
            q = quat_mul(q, quat_from_axis_angle(axis, sign * np.pi / 2))
        return q

    # ------------------------------------------------------------------ facts
    def goal_error(self, i: int, pos=None, quat=None) -> tuple[float, float, float]:
        """(xy error, z error, angle error) of piece i against its goal, taking the
        piece's own symmetries into account."""
        if pos is None:
            pos, quat = self.piece_pose(i)
        goal_pos, goal_quat = self.goal_pose(i)
        angle = min(quat_angle(quat, quat_mul(goal_quat, quat_from_yaw(y))) for y in self.pieces[i].symmetric_yaws)
        delta = pos - goal_pos
        return float(np.hypot(delta[0], delta[1])), float(abs(delta[2])), angle

    def pose_matches_goal(self, i: int) -> bool:
        """Piece i sits at its goal within tolerance, held or not."""
        xy, z, angle = self.goal_error(i)
        return xy <= GOAL_XY_TOL and z <= GOAL_Z_TOL and angle <= GOAL_ANGLE_TOL

    def is_at_goal(self, i: int) -> bool:
        return self.state.held != i and self.pose_matches_goal(i)

    def is_upright(self, i: int) -> bool:
        return bool(quat_to_mat(self.piece_pose(i)[1])[2, 2] >= UPRIGHT_COS)

    def in_board_area(self, i: int) -> bool:
        pos, quat = self.board_pose()
        local = quat_to_mat(quat).T @ (self.piece_pose(i)[0] - pos)
        nx, ny, _ = self.board.size
        return bool(abs(local[0]) <= nx * 0.005 + 0.01 and abs(local[1]) <= ny * 0.005 + 0.01)

    def facts(self) -> list[PieceFacts]:
        out = []
        for i in range(self.n):
            held = self.state.held == i
            at_goal = self.is_at_goal(i)
            out.append(
                PieceFacts(
                    at_goal=at_goal,
                    upright=self.is_upright(i),
                    held=held,
                    misplaced=not held and not at_goal and self.in_board_area(i),
                )
            )
        return out

    def expert(self) -> expert_mod.ExpertDecision:
        return expert_mod.decide(self.colors, self.facts(), self._predecessors, self._successors, self.held_index)

    def expert_steps_to_goal(self, limit: int = 50) -> int | None:
        return expert_mod.steps_to_goal(self.colors, self.facts(), self._predecessors, self._successors,
                                        self.held_index, limit)

    def successors(self, i: int) -> frozenset[int]:
        """The pieces that rest on piece i in the assembled board."""
        return self._successors[i]

    @property
    def held_index(self) -> int | None:
        return None if self.state.held < 0 else self.state.held

    def success(self) -> bool:
        return all(self.is_at_goal(i) for i in range(self.n))

    # ------------------------------------------------------------------ stepping
    def apply(self, action: Action) -> Outcome:
        """Execute one action from the loaded state (the step is spent either way);
        see :func:`primitives.apply`."""
        return primitives.apply(self, action)

    def step_physics(self, steps: int) -> None:
        """Integrate the world ``steps`` physics steps."""
        for _ in range(steps):
            mujoco.mj_step(self.model, self.data)

    def set_gripper(self, pos: np.ndarray, quat: np.ndarray, opening: float | None = None) -> None:
        """Command the gripper (and its fingers) to (pos, quat); ``opening`` changes the
        jaw width, None keeps it."""
        d = self.data
        d.mocap_pos[self._gripper_mocap] = pos
        d.mocap_quat[self._gripper_mocap] = quat
        if opening is not None:
            self.state.gripper_open = opening
        rot = quat_to_mat(quat)
        half = self.state.gripper_open / 2
        for mocap, side in zip(self._finger_mocaps, (1.0, -1.0), strict=True):
            d.mocap_pos[mocap] = pos + rot @ np.array([0.0, side * half, 0.0])
            d.mocap_quat[mocap] = quat

    def gripper_pose(self) -> tuple[np.ndarray, np.ndarray]:
        d = self.data
        return d.mocap_pos[self._gripper_mocap].copy(), d.mocap_quat[self._gripper_mocap].copy()

    def attach(self, i: int) -> None:
        """Weld piece i to the gripper at its current relative pose ("magic attach").

        A piece standing roughly upright (tilted on an uneven bottom) is held
        squared up, as closing jaws square a block: the weld pulls it straight while
        it is lifted."""
        g_pos, g_quat = self.gripper_pose()
        p_pos, p_quat = self.piece_pose(i)
        if self.is_upright(i):
            long_axis = self.pieces[i].long_axis
            direction = quat_to_mat(p_quat)[:, long_axis]
            p_quat = quat_from_yaw(float(np.arctan2(direction[1], direction[0])) - long_axis * np.pi / 2)
        rel_pos = quat_to_mat(g_quat).T @ (p_pos - g_pos)
        rel_quat = quat_mul(quat_conj(g_quat), p_quat)
        self.model.eq_data[self._weld_ids[i], 3:10] = np.concatenate([rel_pos, rel_quat])
        self.data.eq_active[self._weld_ids[i]] = 1
        self.state.held = i

    def release(self) -> None:
        if self.state.held >= 0:
            self.data.eq_active[self._weld_ids[self.state.held]] = 0
        self.state.held = -1

    def held_offset(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        row = self.model.eq_data[self._weld_ids[i]]
        return row[3:6].copy(), row[6:10].copy()

    # ------------------------------------------------------------------ images
    def refresh(self) -> None:
        """Recompute poses, cameras and lights for the current state; touches nothing
        the integrator reads, so it never changes the physics."""
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)

    def render(self, size: tuple[int, int]) -> np.ndarray:
        width, height = size
        if not (1 <= width <= MAX_RENDER_SIZE and 1 <= height <= MAX_RENDER_SIZE):
            raise ValueError(f"image size must be within 1..{MAX_RENDER_SIZE} per side, got {width}x{height}")
        renderer = self._renderers.get((width, height))
        if renderer is None:
            # an offscreen buffer of the render's own size, not the scene's largest: the
            # same pixels, and the renderer's set-up (most of a reset) takes half the time
            self.model.vis.global_.offwidth, self.model.vis.global_.offheight = width, height
            renderer = self._renderers[(width, height)] = mujoco.Renderer(self.model, height=height, width=width)
        self.refresh()
        renderer.update_scene(self.data, camera="observer")
        return renderer.render().copy()

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()


def _box_corners(piece: PieceGeometry) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)
    return np.concatenate([c + signs * h for c, h in zip(piece.box_centers, piece.box_halves, strict=True)])
