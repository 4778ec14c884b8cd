"""The simulator role, in process: reset / step / rollout / expert / describe as pure
functions of (task, state token, action), over a cache of compiled scenes.

The HTTP routes in ``app.py`` only translate to and from these calls, and the
orchestrator uses this class directly when it runs without services, so both paths
return the same wire models.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor

from services.common.actions import parse_action
from services.common.images import encode_image
from services.common.schemas import (
    DescribeResponse,
    ExpertResponse,
    PieceFactsModel,
    PieceInfo,
    ResetResponse,
    RolloutResponse,
    StepResponse,
    TaskSpec,
)

from .assembly.env import AssemblyEnv, TaskConfig
from .assembly.generator import BoardGenerationError
from .assembly.state import text_to_token, token_to_text

DEFAULT_IMAGE_SIZE = (224, 224)


class TaskError(ValueError):
    """A task spec that builds no board."""


def task_config(task: TaskSpec) -> TaskConfig:
    return TaskConfig(
        seed=task.seed,
        min_pieces=task.min_pieces,
        max_pieces=task.max_pieces,
        failure_rate=task.failure_rate,
        generator_version=task.generator_version,
    )


class Simulator:
    """Thread-safe. All MuJoCo work runs on one thread owned by the simulator: an
    EGL context can be current in one thread only, and physics is CPU-bound, so a
    process serves one call at a time (scale with processes)."""

    def __init__(self, cache_size: int = 16, default_image_size: tuple[int, int] = DEFAULT_IMAGE_SIZE,
                 state_key: bytes | None = None):
        self.cache_size = cache_size
        self.state_key = state_key  # sign every state token and refuse tokens without this key's signature
        self.default_image_size = default_image_size
        self._envs: OrderedDict[TaskConfig, AssemblyEnv] = OrderedDict()  # touched on the sim thread only
        self.cache_hits = 0
        self.cache_misses = 0
        self.warmed = False
        self._sim_thread_id: int | None = None
        self._thread = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mujoco",
                                          initializer=self._remember_sim_thread)

    def _remember_sim_thread(self) -> None:
        self._sim_thread_id = threading.get_ident()

    def _on_sim_thread(self, fn, *args):
        return self._thread.submit(fn, *args).result()

    def warm_up(self, seed: int = 0) -> None:
        """Compile one scene and render it: proves MuJoCo and the GL backend work
        before the service says it is ready."""
        self.reset(TaskSpec(seed=seed), 0, (32, 32))
        self.warmed = True

    def close(self) -> None:
        """Free the renderers on the thread that owns their GL context."""
        thread, self._thread = self._thread, None
        if thread is None:
            return

        def close_all() -> None:
            for env in self._envs.values():
                env.close()
            self._envs.clear()

        if threading.get_ident() == self._sim_thread_id:  # dropped on its own thread: it cannot wait for itself
            close_all()
            thread.shutdown(wait=False)
            return
        thread.submit(close_all).result()
        thread.shutdown()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # interpreter shutdown: nothing left to free
            pass

    @property
    def cached_scenes(self) -> int:
        return len(self._envs)

    def _scene(self, task: TaskSpec) -> AssemblyEnv:
        """The compiled scene of a task, from the LRU cache (runs on the sim thread)."""
        config = task_config(task)
        env = self._envs.get(config)
        if env is not None:
            self._envs.move_to_end(config)
            self.cache_hits += 1
            return env
        try:
            env = AssemblyEnv(config)
        except BoardGenerationError as exc:
            raise TaskError(f"task {task.model_dump()} builds no board: {exc}") from exc
        self.cache_misses += 1
        self._envs[config] = env
        while len(self._envs) > self.cache_size:
            self._envs.popitem(last=False)[1].close()  # on the sim thread, as its GL context requires
        return env

    def _size(self, image_size: tuple[int, int] | None) -> tuple[int, int]:
        return image_size or self.default_image_size

    # ------------------------------------------------------------------ the role
    def reset(self, task: TaskSpec, init_seed: int, image_size: tuple[int, int] | None = None) -> ResetResponse:
        return self._on_sim_thread(self._reset, task, init_seed, image_size)

    def step(self, task: TaskSpec, state: str, action: str, image_size: tuple[int, int] | None = None) -> StepResponse:
        return self._on_sim_thread(self._step, task, state, action, image_size)

    def rollout(self, task: TaskSpec, state: str, actions: list[str], image_size: tuple[int, int] | None = None,
                return_frames: bool = False) -> RolloutResponse:
        return self._on_sim_thread(self._rollout, task, state, actions, image_size, return_frames)

    def expert(self, task: TaskSpec, state: str) -> ExpertResponse:
        return self._on_sim_thread(self._expert, task, state)

    def describe(self, task: TaskSpec) -> DescribeResponse:
        return self._on_sim_thread(self._describe, task)

    def _reset(self, task: TaskSpec, init_seed: int, image_size: tuple[int, int] | None = None) -> ResetResponse:
        env = self._scene(task)
        started = time.perf_counter()
        goal, image = env.reset(init_seed, self._size(image_size))
        return ResetResponse(
            state=token_to_text(env.token(), self.state_key),
            goal_image=encode_image(goal),
            image=encode_image(image),
            colors=list(env.colors),
            pieces=_pieces(env),
            info={"step": 0, "holding": None, "reset_ms": round(1000 * (time.perf_counter() - started), 2)},
        )

    def _step(self, task: TaskSpec, state: str, action: str, image_size: tuple[int, int] | None = None) -> StepResponse:
        env = self._scene(task)
        parsed = parse_action(action, env.colors)
        env.load(text_to_token(state, self.state_key))
        started = time.perf_counter()
        outcome = env.apply(parsed)
        physics_ms = 1000 * (time.perf_counter() - started)
        started = time.perf_counter()
        image = env.render(self._size(image_size))
        render_ms = 1000 * (time.perf_counter() - started)
        return StepResponse(
            state=token_to_text(env.token(), self.state_key),
            image=encode_image(image),
            executed=outcome.executed,
            reason=outcome.reason,
            success=env.success(),
            info=_info(env, outcome.physics_steps, physics_ms=physics_ms, render_ms=render_ms),
        )

    def _rollout(
        self,
        task: TaskSpec,
        state: str,
        actions: list[str],
        image_size: tuple[int, int] | None = None,
        return_frames: bool = False,
    ) -> RolloutResponse:
        env = self._scene(task)
        parsed = [parse_action(a, env.colors) for a in actions]  # all valid before anything runs
        env.load(text_to_token(state, self.state_key))
        size = self._size(image_size)
        executed, reasons, frames, physics_steps = [], [], [], 0
        for action in parsed:
            outcome = env.apply(action)
            executed.append(outcome.executed)
            reasons.append(outcome.reason)
            physics_steps += outcome.physics_steps
            if return_frames:
                frames.append(encode_image(env.render(size)))
        image = frames[-1] if return_frames else encode_image(env.render(size))
        return RolloutResponse(
            state=token_to_text(env.token(), self.state_key),
            image=image,
            frames=frames if return_frames else None,
            executed=executed,
            reasons=reasons,
            success=env.success(),
            info=_info(env, physics_steps),
        )

    def _expert(self, task: TaskSpec, state: str) -> ExpertResponse:
        env = self._scene(task)
        env.load(text_to_token(state, self.state_key))
        decision = env.expert()
        return ExpertResponse(
            action=decision.action,
            acceptable=decision.acceptable,
            piece_status=decision.piece_status,
            task_status=decision.task_status,
            steps_to_goal=env.expert_steps_to_goal(),
            piece_facts={color: PieceFactsModel(at_goal=f.at_goal, upright=f.upright, held=f.held,
                                                misplaced=f.misplaced)
                         for color, f in zip(env.colors, env.facts(), strict=True)},
        )

    def _describe(self, task: TaskSpec) -> DescribeResponse:
        env = self._scene(task)
        board = env.board
        return DescribeResponse(
            seed=board.seed,
            colors=list(env.colors),
            board_color=board.board_color,
            pieces=_pieces(env),
            edges=[(env.colors[a], env.colors[b]) for a, b in board.edges],
            board_size=list(board.size),
            depth=board.depth(),
            generator_version=board.version,
        )


def _pieces(env: AssemblyEnv) -> list[PieceInfo]:
    return [
        PieceInfo(color=p.color, kind=p.kind, index=p.index, num_voxels=p.voxel_count) for p in env.board.pieces
    ]


def _info(env: AssemblyEnv, physics_steps: int, **timings: float) -> dict:
    holding = env.held_index
    info = {
        "step": env.state.step,
        "holding": None if holding is None else env.colors[holding],
        "physics_steps": physics_steps,
    }
    info.update({name: round(value, 2) for name, value in timings.items()})
    return info
