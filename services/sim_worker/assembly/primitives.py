"""Scripted controllers for the four primitives, stepping real MuJoCo physics.

The gripper is a mocap body moved along eased straight-line segments; a grasp welds
the piece to it at its current relative pose. Insertion descends straight down and
gives up when the piece lags behind the commanded height (stopped by contact), so
the order of insertion is enforced by the geometry, not by rules.

:func:`apply` dispatches one action to its primitive. The controllers drive an
``AssemblyEnv`` through its public methods; this module never imports ``env.py``
(which imports this one), so the environment is named for type checking only.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from services.common.actions import DONE, Action

from .geometry import (
    quat_from_axis_angle,
    quat_from_yaw,
    quat_mul,
    quat_slerp,
    quat_to_mat,
    rotation_between,
    wrap_angle,
)
from .scene import FIXTURE_HALF, FIXTURE_POS, GRIPPER_HOME, GRIPPER_OPEN

if TYPE_CHECKING:
    from .env import AssemblyEnv

TRAVEL_HEIGHT = 0.16  # lowest gripper height for moves across the table
TRAVEL_SPEED = 0.5  # m/s, mean speed of eased moves in free space with a piece
EMPTY_SPEED = 1.0  # m/s, the same with an empty hand
VERTICAL_SPEED = 0.25
SLOW_SPEED = 0.2  # m/s, the guarded descent into the board
FINAL_SPEED = 0.05  # m/s, the last centimetres before the goal
FINAL_DISTANCE = 0.015
PRESENT_XY = (-0.22, -0.12)  # where a held piece is shown to the camera between actions
LIFT_ZONE = 0.03  # metres next to a contact that are always simulated
STUCK_LAG = 0.002  # piece this far behind the commanded height = blocked by contact
SETTLE_STEPS = 40
PRESS_DEPTH = 0.001  # command a little below the goal so the piece seats
INSERT_FAILURE_OFFSET = 0.006  # a random insert failure misses the slot by this much
DROP_HEIGHT = 0.04  # a random put-down failure drops the piece from here

Watch = Callable[[], bool]


@dataclass
class Outcome:
    executed: bool
    reason: str | None
    physics_steps: int = 0


def apply(env: AssemblyEnv, action: Action) -> Outcome:
    """Execute one action from the env's loaded state (the step is spent either way)."""
    env.state.step += 1
    if action.verb == DONE:
        return Outcome(True, None)
    if action.color not in env.colors:
        return Outcome(False, f"there is no {action.color} piece on this board (pieces: {', '.join(env.colors)})")
    return run_primitive(env, action.verb, env.colors.index(action.color))


def run_primitive(env: AssemblyEnv, verb: str, piece: int) -> Outcome:
    controller = _Controller(env)
    handler = {"pick up": controller.pick_up, "put down": controller.put_down, "insert": controller.insert,
               "reorient": controller.reorient}[verb]
    outcome = handler(piece)
    if outcome.executed:
        controller.retreat()
    outcome.physics_steps = controller.steps
    return outcome


class _Controller:
    def __init__(self, env: AssemblyEnv):
        self.env = env
        self.steps = 0

    # ------------------------------------------------------------ motion
    def move(self, pos, quat=None, speed: float = TRAVEL_SPEED, watch: Watch | None = None,
             eased: bool = True, opening: float | None = None, physics: bool | None = None) -> bool:
        """Move the gripper to (pos, quat); False if ``watch`` stopped the move.

        Moves through free space are kinematic (``physics=False``): the gripper's
        fingers are visual only and the travel height clears everything, so nothing
        can touch; the world is not integrated and a held piece is carried exactly
        at its grasp. Every move that can meet contact (grasp, lift out of the board
        or off the table, descent into the board, placing) steps the physics.
        Default: physics when the hand holds a piece."""
        env = self.env
        start_pos, start_quat = env.gripper_pose()
        quat = start_quat if quat is None else quat
        start_open = env.state.gripper_open
        end_open = start_open if opening is None else opening
        if physics is None:
            physics = env.held_index is not None
        if not physics:
            env.set_gripper(np.asarray(pos, dtype=float), quat, end_open)
            if env.held_index is not None:
                env.set_piece_pose(env.held_index, *self.expected_piece_pose(env.held_index))
            return True
        distance = float(np.linalg.norm(np.subtract(pos, start_pos)))
        turn = 2 * np.arccos(min(1.0, abs(float(np.dot(start_quat, quat)))))
        duration = max(distance / speed, turn / 4.0, abs(end_open - start_open) / 0.4, 0.01)
        n = max(1, int(round(duration / env.model.opt.timestep)))
        for k in range(1, n + 1):
            t = k / n
            s = 0.5 - 0.5 * np.cos(np.pi * t) if eased else t
            env.set_gripper(start_pos + s * np.subtract(pos, start_pos), quat_slerp(start_quat, quat, s),
                            start_open + s * (end_open - start_open))
            env.step_physics(1)
            self.steps += 1
            if watch is not None and watch():
                return False
        return True

    def settle(self, steps: int = SETTLE_STEPS) -> None:
        self.env.step_physics(steps)
        self.steps += steps

    def travel_height(self, quats=()) -> float:
        """Gripper height for crossing the table: the held piece, in each orientation
        the gripper will take, must pass 2 cm over everything else."""
        env = self.env
        held = env.held_index
        tops = [env.board_pose()[0][2] + env.board.base_height * 0.01]
        tops += [env.piece_corners(j)[:, 2].max() for j in range(env.n) if j != held]
        height = max(tops) + 0.02
        if held is None:
            return max(TRAVEL_HEIGHT, height + 0.06)
        quats = list(quats) + [env.gripper_pose()[1]]
        depth = max(-self.piece_bottom_below_gripper(held, q) for q in quats)
        return max(TRAVEL_HEIGHT, height + depth)

    def rise(self, quats=()) -> None:
        """Lift straight up to the travel height: with physics while a held piece may
        still touch its surroundings, kinematically above that."""
        pos, _ = self.env.gripper_pose()
        z = self.travel_height(quats)
        if pos[2] >= z - 1e-6:
            return
        if self.env.held_index is not None:
            zone = min(z, pos[2] + LIFT_ZONE)
            self.move((pos[0], pos[1], zone), speed=VERTICAL_SPEED)
        self.move((pos[0], pos[1], z), physics=False)

    def traverse(self, xy, quat) -> None:
        """Rise, cross at a safe height turning to ``quat``, stop above ``xy``."""
        self.rise([quat])
        pos, _ = self.env.gripper_pose()
        self.move((xy[0], xy[1], pos[2]), quat, physics=False)

    def lower_to(self, z: float, guard: Watch | None = None, speed: float = SLOW_SPEED) -> bool:
        """Descend to gripper height z: kinematic down to the contact zone, then with
        physics (and the stuck ``guard``) for the last LIFT_ZONE metres."""
        pos, _ = self.env.gripper_pose()
        zone = z + LIFT_ZONE
        if pos[2] > zone:
            self.move((pos[0], pos[1], zone), physics=False)
        return self.move((pos[0], pos[1], z), speed=speed, watch=guard, eased=False)

    def free_speed(self) -> float:
        return EMPTY_SPEED if self.env.held_index is None else TRAVEL_SPEED

    def retreat(self) -> None:
        """Park so the next image shows the scene: an empty gripper behind the board,
        a held piece in plain view of the camera (its orientation matters to the
        policy: a lying piece must be reoriented)."""
        if self.env.held_index is not None:
            self.traverse(PRESENT_XY, self.env.gripper_pose()[1])
            return
        self.traverse(GRIPPER_HOME[:2], self.env.gripper_pose()[1])
        pos, quat = self.env.gripper_pose()
        self.move((pos[0], pos[1], GRIPPER_HOME[2]), physics=False)

    def expected_piece_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Where the weld pulls piece i for the current gripper command."""
        g_pos, g_quat = self.env.gripper_pose()
        rel_pos, rel_quat = self.env.held_offset(i)
        return g_pos + quat_to_mat(g_quat) @ rel_pos, quat_mul(g_quat, rel_quat)

    def lag_watch(self, i: int) -> Watch:
        def stuck() -> bool:
            return self.env.piece_pose(i)[0][2] - self.expected_piece_pose(i)[0][2] > STUCK_LAG

        return stuck

    def gripper_for_piece(self, i: int, piece_pos, piece_quat_z_yaw: float | None = None):
        """Gripper pose that puts the held piece's origin at ``piece_pos``, keeping
        the gripper vertical; the yaw turns by ``piece_quat_z_yaw`` if given."""
        g_pos, g_quat = self.env.gripper_pose()
        if piece_quat_z_yaw is not None:
            g_quat = quat_mul(quat_from_yaw(piece_quat_z_yaw), g_quat)
        rel_pos, _ = self.env.held_offset(i)
        return np.asarray(piece_pos) - quat_to_mat(g_quat) @ rel_pos, g_quat

    def piece_bottom_below_gripper(self, i: int, g_quat) -> float:
        """Height of the held piece's lowest corner relative to the gripper origin."""
        rel_pos, rel_quat = self.env.held_offset(i)
        corners = self.env.piece_corners(i, quat_to_mat(g_quat) @ rel_pos, quat_mul(g_quat, rel_quat))
        return float(corners[:, 2].min())

    # ------------------------------------------------------------ grasp
    def grasp_pose(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Top-down grasp at the top centre of the piece, fingers across its long axis."""
        env = self.env
        pos, quat = env.piece_pose(i)
        corners = env.piece_corners(i)
        top = corners[:, 2].max()
        height = top - corners[:, 2].min()
        long_dir = quat_to_mat(quat)[:, env.pieces[i].long_axis]
        yaw = float(np.arctan2(long_dir[1], long_dir[0]))
        _, g_quat = env.gripper_pose()
        current = 2 * np.arctan2(g_quat[3], g_quat[0])
        yaw = current + wrap_angle(yaw - current)
        if abs(wrap_angle(yaw + np.pi - current)) < abs(wrap_angle(yaw - current)):
            yaw += np.pi  # the jaw is symmetric: turn the short way
        grip_depth = min(0.012, 0.5 * height)
        return np.array([pos[0], pos[1], top - grip_depth]), quat_from_yaw(yaw)

    def close_width(self, i: int) -> float:
        return float(min(2 * self.env.pieces[i].half_extent[:2].min(), GRIPPER_OPEN))

    def grab(self, i: int, fail: bool) -> None:
        """Descend on piece i, close, attach (unless a random failure), lift."""
        grasp_pos, grasp_quat = self.grasp_pose(i)
        self.traverse(grasp_pos[:2], grasp_quat)
        self.move(grasp_pos, speed=VERTICAL_SPEED)
        self.move(grasp_pos, opening=self.close_width(i))
        if not fail:
            self.env.attach(i)
        else:
            self.move(grasp_pos, opening=GRIPPER_OPEN)
        self.rise()

    def open_and_release(self) -> None:
        self.env.release()
        pos, _ = self.env.gripper_pose()
        self.move(pos, opening=GRIPPER_OPEN)

    # ------------------------------------------------------------ primitives
    def random_failure(self) -> bool:
        rate = self.env.task.failure_rate
        return rate > 0 and bool(self.env.rng.random() < rate)

    def pick_up(self, i: int) -> Outcome:
        env = self.env
        color = env.colors[i]
        if env.held_index is not None:
            return Outcome(False, f"cannot pick up {color}: the gripper already holds {env.colors[env.held_index]}")
        on_top = [env.colors[j] for j in env.successors(i) if env.is_at_goal(j)]
        if env.is_at_goal(i) and on_top:
            return Outcome(False, f"cannot pick up {color}: {', '.join(on_top)} rests on it in the board")
        fail = self.random_failure()
        self.grab(i, fail)
        return Outcome(True, f"the grasp on {color} slipped (random failure)" if fail else None)

    def put_down(self, i: int) -> Outcome:
        env = self.env
        color = env.colors[i]
        if env.held_index != i:
            return Outcome(False, _not_holding(env, color, "put down"))
        fail = self.random_failure()
        home = env.state.homes[i]
        _, g_quat = env.gripper_pose()
        # Keep the piece's current yaw offset but turn it to its home yaw.
        long_axis = env.pieces[i].long_axis
        piece_yaw = _yaw_of(self.expected_piece_pose(i)[1], long_axis)
        turn = wrap_angle(home[2] + long_axis * np.pi / 2 - piece_yaw)
        if abs(turn) > np.pi / 2:
            turn = wrap_angle(turn + np.pi)
        target_quat = quat_mul(quat_from_yaw(turn), g_quat)
        bottom = self.piece_bottom_below_gripper(i, target_quat)
        clearance = DROP_HEIGHT if fail else 0.002
        rel_pos, _ = env.held_offset(i)
        g_xy = np.array(home[:2]) - (quat_to_mat(target_quat) @ rel_pos)[:2]
        self.traverse(g_xy, target_quat)
        self.lower_to(clearance - bottom, guard=self.lag_watch(i))
        self.open_and_release()
        self.settle()
        self.rise()
        return Outcome(True, f"{color} slipped from the gripper (random failure)" if fail else None)

    def insert(self, i: int) -> Outcome:
        env = self.env
        color = env.colors[i]
        if env.held_index != i:
            return Outcome(False, _not_holding(env, color, "insert"))
        fail = self.random_failure()
        goal_pos, goal_quat = env.goal_pose(i)
        piece = env.pieces[i]
        # Turn the gripper about z so the piece's long axis matches the goal's (the
        # nearest symmetric goal yaw when upright); a lying piece keeps its wrong roll.
        held_yaw = _yaw_of(self.expected_piece_pose(i)[1], piece.long_axis)
        goal_yaw = _yaw_of(goal_quat, piece.long_axis)
        symmetries = piece.symmetric_yaws if env.is_upright(i) else (0.0,)
        turn = min((wrap_angle(goal_yaw + sym - held_yaw) for sym in symmetries), key=abs)
        target = goal_pos.copy()
        if fail:
            target[:2] += INSERT_FAILURE_OFFSET * np.array([np.cos(goal_yaw), np.sin(goal_yaw)]).dot(
                [[0, 1], [-1, 0]]
            )
        g_goal, g_quat = self.gripper_for_piece(i, target, turn)
        bottom = self.piece_bottom_below_gripper(i, g_quat)
        board_top = env.board_pose()[0][2] + env.board.size[2] * 0.01
        start_z = max(g_goal[2], board_top + 0.01 - bottom)
        self.traverse(g_goal[:2], g_quat)
        self.move((g_goal[0], g_goal[1], start_z), physics=False)
        stuck = self.lag_watch(i)
        slow_end = g_goal[2] + FINAL_DISTANCE
        reached = True
        if start_z > slow_end:
            reached = self.move((g_goal[0], g_goal[1], slow_end), speed=SLOW_SPEED, watch=stuck, eased=False)
        if reached:
            reached = self.move((g_goal[0], g_goal[1], g_goal[2] - PRESS_DEPTH), speed=FINAL_SPEED, watch=stuck,
                                eased=False)
        if not reached:
            height = env.piece_pose(i)[0][2] - goal_pos[2]
            self.rise()
            why = "random failure: missed the slot, " if fail else ""
            return Outcome(True, f"{why}{color} was stopped by contact {height * 1000:.0f} mm above its goal")
        if not env.pose_matches_goal(i):
            self.rise()
            return Outcome(True, f"{color} does not fit its slot in this orientation")
        self.open_and_release()
        self.settle()
        self.rise()
        if not env.is_at_goal(i):
            return Outcome(True, f"{color} did not stay in its slot")
        return Outcome(True, None)

    def reorient(self, i: int) -> Outcome:
        """Turn the held piece 90 degrees on the fixture: upright if it lay on its side,
        on its side if it stood upright; then regrasp it from the top."""
        env = self.env
        color = env.colors[i]
        if env.held_index != i:
            return Outcome(False, _not_holding(env, color, "reorient"))
        fail = self.random_failure()
        g_pos, g_quat = env.gripper_pose()
        _, p_quat = self.expected_piece_pose(i)
        up = quat_to_mat(p_quat)[:, 2]
        if up[2] >= 0.9:
            long_dir = quat_to_mat(p_quat)[:, env.pieces[i].long_axis]
            correction = quat_from_axis_angle(long_dir, np.pi / 2)
        else:
            correction = rotation_between(up, np.array([0.0, 0.0, 1.0]))
        turned_quat = quat_mul(correction, g_quat)
        rel_pos, _ = env.held_offset(i)
        bottom = self.piece_bottom_below_gripper(i, turned_quat)
        top_of_fixture = 2 * FIXTURE_HALF[2]
        offset = quat_to_mat(turned_quat) @ rel_pos
        above = np.array([FIXTURE_POS[0] - offset[0], FIXTURE_POS[1] - offset[1]])
        self.traverse(above, turned_quat)
        self.lower_to(top_of_fixture + 0.002 - bottom, guard=self.lag_watch(i))
        self.open_and_release()
        self.settle()
        pos, _ = env.gripper_pose()
        self.move((pos[0], pos[1], pos[2] + 0.05))
        if fail:
            self.rise()
            return Outcome(True, f"the regrasp of {color} failed (random failure); it stays on the fixture")
        self.grab(i, fail=False)
        return Outcome(True, None)


def _yaw_of(quat, long_axis: int) -> float:
    direction = quat_to_mat(quat)[:, long_axis]
    return float(np.arctan2(direction[1], direction[0]))


def _not_holding(env: AssemblyEnv, color: str, verb: str) -> str:
    if env.held_index is None:
        return f"cannot {verb} {color}: the gripper is empty"
    return f"cannot {verb} {color}: the gripper holds {env.colors[env.held_index]}"
