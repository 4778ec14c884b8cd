"""HTTP routes of the sim_worker: they translate wire models to ``Simulator`` calls
and simulator errors to 4xx answers, nothing more (DESIGN.md section 3.1)."""

from __future__ import annotations

import asyncio
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI
from prometheus_client import Counter, Gauge, Histogram

from services.common.actions import parse_action
from services.common.http import ClientError, NotReady, ThreadLane, create_app
from services.common.schemas import (
    DescribeRequest,
    DescribeResponse,
    ExpertRequest,
    ExpertResponse,
    ResetRequest,
    ResetResponse,
    RolloutRequest,
    RolloutResponse,
    StepRequest,
    StepResponse,
    image_size_wh,
)
from services.common.settings import SimWorkerSettings, load_settings
from services.common.version import VERSION

from .assembly.state import StateTokenError
from .simulator import Simulator, TaskError

# Threads that wait for the simulator at once. Its MuJoCo work runs on one thread of
# its own, so more would only wait; two keep the next call queued behind the current.
SIMULATION_THREADS = 2


def create_sim_app(settings: SimWorkerSettings | None = None, simulator: Simulator | None = None) -> FastAPI:
    settings = settings or load_settings(SimWorkerSettings)
    size = (settings.default_image_size, settings.default_image_size)
    sim = simulator or Simulator(cache_size=settings.model_cache_size, default_image_size=size,
                                 state_key=settings.state_key_bytes())
    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        try:
            await asyncio.to_thread(sim.warm_up)
        except Exception as exc:  # stay up and say why on /readyz
            warm_up_error.append(f"{type(exc).__name__}: {exc}")
        yield
        sim.close()

    def ready() -> bool:
        if warm_up_error:
            raise NotReady(f"simulator warm-up failed: {warm_up_error[0]}")
        if not sim.warmed:
            raise NotReady("simulator is warming up")
        return True

    warm_up_error: list[str] = []
    app = create_app("ReflectVLM sim_worker", VERSION, settings=settings, ready_check=ready, lifespan=lifespan)
    registry = app.state.registry
    primitive_seconds = Histogram(
        "reflectvlm_sim_primitive_seconds",
        "wall time of one executed action (physics and render)",
        ["verb"],
        registry=registry,
        buckets=(0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1, 2, 5),
    )
    actions_total = Counter(
        "reflectvlm_sim_actions_total", "actions stepped, by verb and whether they executed", ["verb", "executed"],
        registry=registry,
    )
    cached_scenes = Gauge("reflectvlm_sim_cached_scenes", "compiled scenes in the cache", registry=registry)
    cache_events = Counter("reflectvlm_sim_cache_events_total", "scene cache lookups", ["result"], registry=registry)

    def image_size(requested) -> tuple[int, int]:
        width, height = image_size_wh(requested, size)
        if max(width, height) > settings.max_image_size:
            raise ClientError(
                422, f"image_size {width}x{height} exceeds this worker's limit of {settings.max_image_size} per side"
            )
        return width, height

    def call(fn, *args, **kwargs):
        hits, misses = sim.cache_hits, sim.cache_misses
        try:
            return fn(*args, **kwargs)
        except (StateTokenError, TaskError) as exc:
            raise ClientError(422, str(exc)) from exc
        finally:
            cache_events.labels("hit").inc(sim.cache_hits - hits)
            cache_events.labels("miss").inc(sim.cache_misses - misses)
            cached_scenes.set(sim.cached_scenes)

    def timed_action(verb_source: list[str], fn, *args, **kwargs):
        started = time.perf_counter()
        result = call(fn, *args, **kwargs)
        elapsed = (time.perf_counter() - started) / max(1, len(verb_source))
        executed = result.executed if isinstance(result.executed, list) else [result.executed]
        for text, done in zip(verb_source, executed, strict=False):
            verb = parse_action(text).verb  # the simulator already accepted every action
            primitive_seconds.labels(verb).observe(elapsed)
            actions_total.labels(verb, str(done).lower()).inc()
        return result

    # Simulation calls wait on a lane of their own, not in the pool sync routes share,
    # so the probes answer however many calls are waiting for the simulator.
    lane = ThreadLane("simulation", SIMULATION_THREADS)

    @app.post("/v1/reset", response_model=ResetResponse, tags=["simulator"])
    async def reset(req: ResetRequest) -> ResetResponse:
        """New episode: random board pose and table spots from ``init_seed``; the goal
        image is the board fully assembled."""
        return await lane.run(call, sim.reset, req.task, req.init_seed, image_size(req.image_size))

    @app.post("/v1/step", response_model=StepResponse, tags=["simulator"])
    async def step(req: StepRequest) -> StepResponse:
        """Execute one action from ``state``; a failed precondition spends the step
        (``executed: false`` with a reason)."""
        return await lane.run(timed_action, [req.action], sim.step, req.task, req.state, req.action,
                              image_size(req.image_size))

    @app.post("/v1/rollout", response_model=RolloutResponse, tags=["simulator"])
    async def rollout(req: RolloutRequest) -> RolloutResponse:
        """Execute a plan from ``state`` (reflection with the simulator, MCTS)."""
        return await lane.run(timed_action, req.actions, sim.rollout, req.task, req.state, req.actions,
                              image_size(req.image_size), req.return_frames)

    @app.post("/v1/expert", response_model=ExpertResponse, tags=["simulator"])
    async def expert(req: ExpertRequest) -> ExpertResponse:
        """The privileged oracle (Algorithm 3): its action, every acceptable action,
        and the statuses it decided from."""
        return await lane.run(call, sim.expert, req.task, req.state)

    @app.post("/v1/describe", response_model=DescribeResponse, tags=["simulator"])
    async def describe(req: DescribeRequest) -> DescribeResponse:
        """The board: pieces, colours, dependency edges, size."""
        return await lane.run(call, sim.describe, req.task)

    app.state.simulator = sim
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (several worker processes)."""
    return create_sim_app()
