"""``reflectvlm/Assembly-v0``: the assembly simulator as a gymnasium environment.

A thin adapter over the simulator role (:class:`orchestrator.clients.SimClient`): every
``reset`` and ``step`` is one ``/v1/reset`` or ``/v1/step`` call, carried out either by
the in-process :class:`~services.sim_worker.simulator.Simulator` or by a sim worker over
HTTP (:class:`~orchestrator.clients.HttpSimClient`), whichever the ``sim`` argument
names. Both give the same states and the same pixels (the image codec is lossless).

Observation
    ``{"image": current frame, "goal_image": the board assembled}``, each
    ``uint8 (height, width, 3)`` RGB from the fixed observation camera, at
    ``image_size`` (default 224x224, the simulator's).

Action
    ``Discrete(NUM_ACTIONS)``, ``NUM_ACTIONS = len(VERBS) * MAX_PIECES + 1 = 33``:
    index ``verb * MAX_PIECES + slot`` is ``f"{VERBS[verb]} {colors[slot]}"`` (verbs in
    :data:`~services.common.actions.VERBS` order: pick up, put down, reorient, insert;
    ``colors`` the board's colours in the order ``/v1/reset`` lists them, also
    ``info["colors"]``), and index ``DONE_INDEX = 32`` is ``done``. :func:`action_text`,
    :func:`action_index` and :func:`action_mask` convert. ``step`` also takes the text
    form (``"pick up red"``), read by the project's one parser
    (:func:`~services.common.actions.parse_action`).

    A board has 2 to 8 pieces, so some indices name an empty colour slot. Every index
    of the space is a legal step (random agents and ``check_env`` sample the whole
    space): such a step is refused the way the simulator refuses a broken
    precondition: it is spent, nothing moves, ``info["executed"]`` is False and
    ``info["reason"]`` says why. ``info["action_mask"]`` marks the indices that name a
    piece (``action_space.sample(mask=info["action_mask"])``). What is outside the
    space is an error (an :class:`~services.common.actions.ActionError`, a
    ValueError): an index out of range, or a text that does not parse or names a colour
    the board does not have (the sim worker's 422).

Reward, ending
    reward 1.0 on the step that assembles the board, else 0.0; ``terminated`` on
    success or after ``done``; ``truncated`` when ``max_steps`` (default 50, the
    episode loop's ``MAX_STEPS``) steps are spent without either.

Seeding
    ``reset(seed=s)`` seeds ``np_random``; each reset then draws, in this order, a board
    from ``tasks`` and an ``init_seed`` in ``[0, 2**31)`` (the table layout). So the same
    ``s`` gives the same board, the same physics and the same images, and a reset
    without a seed continues the stream. ``options`` override either draw:
    ``{"task": 1000005 | TaskSpec | {"seed": ..., "failure_rate": ...}, "init_seed": 0}``
    (the draws still happen, so the stream does not depend on the options).
    ``tasks`` (constructor) is where boards come from: a task set name of
    :mod:`~services.sim_worker.assembly.tasksets` (default ``"train"``, seeds 0-999;
    ``"eval100"``, ``"seeds:<a>-<b>"``), a list of seeds or task specs, or one task
    (an int seed, a :class:`TaskSpec` or its dict), which then plays every episode.

Vector envs
    ``gymnasium.vector.AsyncVectorEnv`` runs one env per process (``MUJOCO_GL=egl`` in the
    environment; the default ``"egl"`` is set when MuJoCo is first imported). MuJoCo's EGL
    renderer does not survive a fork: once this process has stepped an in-process env,
    start the workers with ``context="spawn"`` (a forked worker refuses with a
    RuntimeError that says so rather than hanging).

Info
    ``colors``, ``num_pieces``, ``task`` (the TaskSpec as a dict), ``task_seed``,
    ``init_seed``, ``step`` (steps spent), ``success``, ``holding`` (the colour in the
    gripper or None), ``action_mask``; after a step also ``action`` (its canonical text,
    None for an empty slot), ``action_index``, ``executed`` and ``reason``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from services.common.actions import DONE, VERBS, Action, ActionError, format_action, parse_action
from services.common.images import decode_image
from services.common.schemas import MAX_IMAGE_SIDE, MAX_PIECES, MIN_IMAGE_SIDE, ImagePayload, TaskSpec
from services.sim_worker.assembly.tasksets import task_set

from ..clients import SimClient
from ..episode import MAX_STEPS

DONE_INDEX = len(VERBS) * MAX_PIECES
NUM_ACTIONS = DONE_INDEX + 1
DEFAULT_IMAGE_SIZE = 224  # the simulator's default render size (services.sim_worker.simulator.DEFAULT_IMAGE_SIZE)
INIT_SEED_RANGE = 2**31  # init seeds drawn from np_random are in [0, INIT_SEED_RANGE)
RESET_OPTIONS = ("task", "init_seed")

TaskLike = int | TaskSpec | Mapping[str, Any]

# The process whose in-process simulator renders (EGL there cannot be used by a fork of it).
_IN_PROCESS_PID: int | None = None


# --------------------------------------------------------------------------- index <-> text


def _check_index(index: Any) -> int:
    if isinstance(index, np.ndarray) and index.shape == () and np.issubdtype(index.dtype, np.integer):
        index = index.item()
    if isinstance(index, bool) or not isinstance(index, int | np.integer):
        raise ActionError(f"an action is an index in 0..{NUM_ACTIONS - 1} or an action text, "
                          f"got {type(index).__name__} {index!r}", got=repr(index))
    index = int(index)
    if not 0 <= index < NUM_ACTIONS:
        raise ActionError(f"action index {index} is out of range: expected 0..{NUM_ACTIONS - 1} "
                          f"(verb * {MAX_PIECES} + colour slot, {DONE_INDEX} = {DONE!r})", got=str(index))
    return index


def _slot_action(index: int, colors: Sequence[str]) -> tuple[str, int, str | None]:
    """(verb, slot, colour or None for an empty slot) of a checked index below DONE_INDEX."""
    verb, slot = divmod(index, MAX_PIECES)
    return VERBS[verb], slot, colors[slot] if slot < len(colors) else None


def _empty_slot_message(index: int, verb: str, slot: int, colors: Sequence[str]) -> str:
    return (f"action index {index} ({verb!r} on colour slot {slot}) names no piece: this board has "
            f"{len(colors)} pieces, slots 0-{len(colors) - 1} = {', '.join(colors)}")


def action_text(index: int, colors: Sequence[str]) -> str:
    """The action text of ``index`` on a board with these colours (in ``/v1/reset``'s
    order): ``verb * MAX_PIECES + slot`` -> ``"<verb> <colors[slot]>"``, ``DONE_INDEX``
    -> ``"done"``. An ActionError for an index out of range or an empty colour slot."""
    index = _check_index(index)
    if index == DONE_INDEX:
        return DONE
    verb, slot, color = _slot_action(index, colors)
    if color is None:
        valid = [str(i) for i in np.flatnonzero(action_mask(colors))]
        raise ActionError(_empty_slot_message(index, verb, slot, colors), got=str(index), valid=valid)
    return format_action(verb, color)


def action_index(action: str | Action, colors: Sequence[str]) -> int:
    """The index of an action text (or :class:`Action`) on a board with these colours;
    an ActionError, listing what is valid, for a text that does not parse or a colour
    the board does not have."""
    parsed = action if isinstance(action, Action) else parse_action(action, colors)
    if parsed.is_done:
        return DONE_INDEX
    if parsed.color not in colors:
        raise ActionError(f"unknown colour {parsed.color!r} in action {str(parsed)!r}: the colours on this board "
                          f"are {', '.join(colors)}", got=parsed.color, valid=tuple(colors))
    return VERBS.index(parsed.verb) * MAX_PIECES + list(colors).index(parsed.color)


def action_mask(colors: Sequence[str]) -> np.ndarray:
    """``int8 (NUM_ACTIONS,)``: 1 where an index names a piece of this board (and ``done``)."""
    if len(colors) > MAX_PIECES:
        raise ValueError(f"a board has at most {MAX_PIECES} pieces, got {len(colors)} colours")
    mask = np.zeros(NUM_ACTIONS, dtype=np.int8)
    for verb in range(len(VERBS)):
        mask[verb * MAX_PIECES: verb * MAX_PIECES + len(colors)] = 1
    mask[DONE_INDEX] = 1
    return mask


# --------------------------------------------------------------------------- tasks and backends


def as_task(task: TaskLike) -> TaskSpec:
    """A TaskSpec from an int seed, a TaskSpec or its dict (a ValueError says what came)."""
    if isinstance(task, TaskSpec):
        return task
    if isinstance(task, int | np.integer) and not isinstance(task, bool):
        return TaskSpec(seed=int(task))
    if isinstance(task, Mapping):
        return TaskSpec.model_validate(dict(task))
    raise ValueError(f"a task is a board seed (int), a TaskSpec or its dict, got {type(task).__name__} {task!r}")


def _task_pool(tasks: str | TaskLike | Sequence[TaskLike]) -> list[TaskSpec]:
    if isinstance(tasks, str):
        return [TaskSpec(seed=seed) for seed in task_set(tasks)]
    if isinstance(tasks, TaskSpec | Mapping | int | np.integer):
        return [as_task(tasks)]
    pool = [as_task(task) for task in tasks]
    if not pool:
        raise ValueError("tasks is empty: expected a task set name, one task, or a non-empty list of tasks")
    return pool


def _image_size(image_size: int | Sequence[int]) -> tuple[int, int]:
    size = (image_size, image_size) if isinstance(image_size, int) else tuple(int(side) for side in image_size)
    if len(size) != 2 or not all(MIN_IMAGE_SIDE <= side <= MAX_IMAGE_SIDE for side in size):
        raise ValueError(f"image_size is a side or (width, height), each in {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE}, "
                         f"got {image_size!r}")
    return size


def connect_sim(sim: SimClient | str | Sequence[str] | None) -> tuple[SimClient, bool]:
    """The simulator an env talks to and whether the env owns it (closes it):
    ``None``: an in-process Simulator; a URL or a list of URLs: sim workers over HTTP
    (round robin, retried); anything else is used as the SimClient it must be.

    A RuntimeError, instead of a hang, for an in-process simulator in a fork of a
    process whose in-process simulator rendered with EGL (vector workers started by
    fork after the parent stepped an env): use the spawn start method there."""
    if sim is None:
        from services.sim_worker.simulator import Simulator  # MuJoCo only where it runs here

        global _IN_PROCESS_PID
        if _IN_PROCESS_PID not in (None, os.getpid()) and os.environ.get("MUJOCO_GL", "egl") == "egl":
            raise RuntimeError(
                f"this process was forked from process {_IN_PROCESS_PID}, which rendered with MuJoCo's EGL backend: "
                "the renderer does not survive a fork (the first render here would hang). Start the workers with "
                "the spawn or forkserver method (gymnasium.vector.AsyncVectorEnv(env_fns, context='spawn'), "
                "gymnasium.make_vec(..., vectorization_mode='async', vector_kwargs={'context': 'spawn'})), fork "
                "before any in-process env renders, or back the envs by a sim worker (sim=URL)")
        _IN_PROCESS_PID = os.getpid()
        return Simulator(cache_size=4), True
    if isinstance(sim, str) or (isinstance(sim, Sequence) and sim and all(isinstance(u, str) for u in sim)):
        from ..clients import HttpSimClient

        return HttpSimClient(sim), True
    missing = [name for name in ("reset", "step", "expert") if not callable(getattr(sim, name, None))]
    if missing:
        raise TypeError(f"sim must be None (in process), a sim worker URL, a list of URLs or a SimClient; "
                        f"got {type(sim).__name__}, which lacks {', '.join(missing)}")
    return sim, False


# --------------------------------------------------------------------------- the env


class AssemblyEnv(gym.Env):
    """The assembly task as a gymnasium environment; see the module docstring for the
    spaces, the action indices, the seeding and the info keys."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        sim: SimClient | str | Sequence[str] | None = None,
        tasks: str | TaskLike | Sequence[TaskLike] = "train",
        image_size: int | Sequence[int] = DEFAULT_IMAGE_SIZE,
        max_steps: int = MAX_STEPS,
        render_mode: str | None = None,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be one of {self.metadata['render_modes']} or None, "
                             f"got {render_mode!r}")
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        self.render_mode = render_mode
        self.max_steps = int(max_steps)
        self.image_size = _image_size(image_size)  # (width, height), as the simulator takes it
        self.tasks = _task_pool(tasks)
        width, height = self.image_size
        frame = spaces.Box(0, 255, shape=(height, width, 3), dtype=np.uint8)
        self.observation_space = spaces.Dict({"image": frame, "goal_image": frame})
        self.action_space = spaces.Discrete(NUM_ACTIONS)
        self._sim_arg = sim
        self._sim: SimClient | None = None  # made on first use: a forked vector worker makes its own
        self._owns_sim = False
        self._task: TaskSpec | None = None
        self._state: str | None = None
        self._init_seed = 0
        self._colors: list[str] = []
        self._goal: np.ndarray | None = None
        self._image: np.ndarray | None = None
        self._steps = 0
        self._success = False
        self._holding: str | None = None
        self._ended = False

    # ------------------------------------------------------------------ properties
    @property
    def sim(self) -> SimClient:
        """The simulator this env steps (made on first use)."""
        if self._sim is None:
            self._sim, self._owns_sim = connect_sim(self._sim_arg)
        return self._sim

    @property
    def task(self) -> TaskSpec | None:
        """The current episode's board (None before the first reset)."""
        return self._task

    @property
    def state(self) -> str | None:
        """The simulator's state token of the current step (fork it with ``sim.rollout``)."""
        return self._state

    @property
    def colors(self) -> list[str]:
        """The current board's colours: colour slot k is ``colors[k]``."""
        return list(self._colors)

    def action_text(self, index: int) -> str:
        """:func:`action_text` on the current board."""
        return action_text(index, self._require_reset("action_text")._colors)

    def action_index(self, action: str | Action) -> int:
        """:func:`action_index` on the current board."""
        return action_index(action, self._require_reset("action_index")._colors)

    def action_mask(self) -> np.ndarray:
        """:func:`action_mask` of the current board."""
        return action_mask(self._require_reset("action_mask")._colors)

    def expert(self):
        """The privileged oracle's answer (``/v1/expert``: action, acceptable actions,
        statuses) for the current state: for imitation learning and baselines."""
        self._require_reset("expert")
        return self.sim.expert(self._task, self._state)

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = dict(options or {})
        unknown = sorted(set(options) - set(RESET_OPTIONS))
        if unknown:
            raise ValueError(f"unknown reset option(s) {', '.join(map(repr, unknown))}: expected "
                             f"{', '.join(map(repr, RESET_OPTIONS))}")
        drawn_task = self.tasks[int(self.np_random.integers(len(self.tasks)))]
        drawn_init = int(self.np_random.integers(INIT_SEED_RANGE))
        task = as_task(options["task"]) if options.get("task") is not None else drawn_task
        init_seed = drawn_init if options.get("init_seed") is None else options["init_seed"]
        if isinstance(init_seed, bool) or not isinstance(init_seed, int | np.integer) or init_seed < 0:
            raise ValueError(f"init_seed must be an int >= 0, got {init_seed!r}")
        out = self.sim.reset(task, int(init_seed), self.image_size)
        self._task, self._init_seed, self._state = task, int(init_seed), out.state
        self._colors = list(out.colors)
        self._goal, self._image = self._decode(out.goal_image), self._decode(out.image)
        self._steps, self._success, self._holding, self._ended = 0, False, None, False
        return self._observation(), self._info()

    def step(self, action: int | str):
        self._require_reset("step")
        if self._ended:
            raise RuntimeError("the episode has ended (terminated or truncated): call reset() before step()")
        index, text, refusal = self._resolve(action)
        self._steps += 1
        if refusal is not None:  # the step is spent and nothing moves
            executed, reason = False, refusal
        else:
            out = self.sim.step(self._task, self._state, text, self.image_size)
            self._state, self._image = out.state, self._decode(out.image)
            executed, reason, self._success = out.executed, out.reason, out.success
            self._holding = out.info.get("holding")
        terminated = self._success or text == DONE
        truncated = not terminated and self._steps >= self.max_steps
        self._ended = terminated or truncated
        info = self._info()
        info.update(action=text, action_index=index, executed=executed, reason=reason)
        return self._observation(), 1.0 if self._success else 0.0, terminated, truncated, info

    def render(self) -> np.ndarray | None:
        """The current frame (``rgb_array``), a copy; None without a render mode."""
        if self.render_mode is None:
            return None
        return self._require_reset("render")._image.copy()

    def close(self) -> None:
        sim, self._sim = self._sim, None
        if sim is not None and self._owns_sim:
            sim.close()

    # ------------------------------------------------------------------ internals
    def _require_reset(self, what: str) -> AssemblyEnv:
        if self._state is None:
            raise RuntimeError(f"call reset() before {what}()")
        return self

    def _resolve(self, action: int | str) -> tuple[int, str | None, str | None]:
        """(index, canonical text or None, refusal reason or None) of a step's action."""
        if isinstance(action, str | Action):
            index = action_index(action, self._colors)
        else:
            index = _check_index(action)
        if index == DONE_INDEX:
            return index, DONE, None
        verb, slot, color = _slot_action(index, self._colors)
        if color is None:
            return index, None, _empty_slot_message(index, verb, slot, self._colors)
        return index, format_action(verb, color), None

    def _decode(self, payload: ImagePayload) -> np.ndarray:
        return decode_image(payload, expected_size=self.image_size)

    def _observation(self) -> dict[str, np.ndarray]:
        return {"image": self._image.copy(), "goal_image": self._goal.copy()}

    def _info(self) -> dict[str, Any]:
        return {
            "colors": list(self._colors),
            "num_pieces": len(self._colors),
            "task": self._task.model_dump(),
            "task_seed": self._task.seed,
            "init_seed": self._init_seed,
            "step": self._steps,
            "success": self._success,
            "holding": self._holding,
            "action_mask": action_mask(self._colors),
        }


__all__ = [
    "DONE_INDEX",
    "NUM_ACTIONS",
    "AssemblyEnv",
    "action_index",
    "action_mask",
    "action_text",
    "as_task",
    "connect_sim",
]
