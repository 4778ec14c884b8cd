"""The orchestrator's REST API (DESIGN.md 3.4): episodes and batch evaluations.

* ``POST /v1/episodes`` ``{task, init_seed, mode, horizon=5, reflect_rounds=1, avoid_refused=false, max_steps=50}`` ->
  ``{episode_id}``; the episode runs in this replica's bounded thread pool and its
  record is rewritten in Redis after every step.
* ``GET /v1/episodes/{id}`` -> the record (status ``running``, ``completed`` or
  ``failed`` with a reason; steps with the executed action, the proposal reflection
  revised, the plan, timings; success; model versions). Any replica answers for any
  episode: records live only in Redis.
* ``GET /v1/episodes/{id}/filmstrip.png``: the episode drawn from its frames in Redis;
  ``GET /v1/episodes/{id}/video.mp4?fps=1``: its video (H.264, one frame per step).
* ``POST /v1/evaluations`` ``{modes, tasks, limit, seeds, max_steps, concurrency}`` ->
  ``{evaluation_id}``; ``GET /v1/evaluations/{id}`` -> status and summary;
  ``POST /v1/evaluations/{id}/resume`` runs the episodes an ``interrupted`` (or
  ``failed``) evaluation has not finished, into the same run directory.

Every record ends: ``completed``, ``failed`` with the reason, or ``interrupted``. The
final write is retried through a Redis outage (``final_write_retry_s``, then on every
heartbeat while the replica lives). Each replica holds a lease in Redis that its
heartbeat renews (``replica_lease_s``); any replica, at start and on every heartbeat,
marks ``interrupted`` the running records of a replica whose lease is gone (killed,
lost). A stopping replica (SIGTERM) starts nothing new, cuts what runs at its next
service call and records evaluations ``interrupted`` with a summary of what finished.

Routes only translate: :class:`Services` builds planners from the configured
clients, :class:`EpisodeRunner` and :class:`EvaluationRunner` run the work and
write it to the :class:`~orchestrator.store.EpisodeStore`. Redis down is a 503 with
the reason; a full queue is a 503 with ``Retry-After``.
"""

from __future__ import annotations

import asyncio
import contextvars
import inspect
import logging
import os
import secrets
import socket
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Annotated, Any

from fastapi import FastAPI, Query, Request
from fastapi.responses import JSONResponse, Response
from prometheus_client import Counter, Gauge
from pydantic import ValidationError

from services.common import VERSION
from services.common.http import ClientError, NotReady, create_app, get_request_id
from services.common.schemas import EpisodeCreated, EpisodeRequest, EvaluationCreated, EvaluationRequest
from services.common.settings import env_var, load_settings

from .clients import CallMetrics, PolicyClient, ServiceError, SimClient
from .dagger.jobs import QueueCollector
from .dagger.service import DaggerEvalRequest, DaggerRunner, DaggerRunRequest  # the DAgger routes (end of the app)
from .episode import run_episode
from .planners import PLANNERS, Planner, create_planner
from .planners.vlm import DEFAULT_HORIZON
from .roles import Roles, RoleSources
from .settings import OrchestratorSettings, WorkerSettings
from .store import EpisodeStore, StoreUnavailable, new_id, now
from .video import DEFAULT_FPS, MAX_FPS, MIN_FPS, NoFramesError, render_video

logger = logging.getLogger("reflectvlm.orchestrator")
REPLICA = f"{socket.gethostname()}:{os.getpid()}"  # this process; each app adds a token of its own (replica_id)


def replica_id() -> str:
    """A replica's id in its records and its lease: host, pid and a random token (a
    restarted container keeps its host name and often its pid)."""
    return f"{REPLICA}:{secrets.token_hex(4)}"


# The wire models (EpisodeRequest, EvaluationRequest and their answers) live in the client
# package, reflectvlm_client.schemas; services.common.schemas re-exports them.


class Busy(Exception):
    """Answered 503 with ``Retry-After``: this replica's queue is full."""


class Cancelled(RuntimeError):
    """The replica is shutting down: the work in progress stops (episodes are recorded
    failed, evaluations interrupted)."""


# --- helpers (no HTTP) --------------------------------------------------------


class FinalWrites:
    """Writes the final state of records so that a Redis outage does not leave them
    ``running``: a write retries with a bounded backoff for up to ``retry_s``; one that
    still fails is kept here and :meth:`flush` (every heartbeat) writes it once Redis
    answers. After :meth:`stopping`, all writes together get ``retry_s`` more at most
    (a stopping replica does not wait 30 s per queued episode)."""

    def __init__(self, store: EpisodeStore, retry_s: float) -> None:
        self.store = store
        self.retry_s = retry_s
        self._kept: dict[tuple[str, str], dict] = {}
        self._lock = threading.Lock()
        self._deadline: float | None = None

    def write(self, kind: str, ident: str, doc: dict) -> bool:
        """Store ``doc``; ``False`` when it could not be yet (kept for :meth:`flush`)."""
        retry_s = self.retry_s
        if self._deadline is not None:
            retry_s = max(0.0, min(retry_s, self._deadline - time.monotonic()))
        try:
            self.store.save(kind, ident, doc, retry_s=retry_s)
        except StoreUnavailable as exc:
            with self._lock:
                self._kept[(kind, ident)] = doc
            logger.error("%s %s ended %s but could not be stored within %.0f s (%s); kept, written again on every "
                         "heartbeat", kind, ident, doc.get("status"), retry_s, exc)
            return False
        with self._lock:
            self._kept.pop((kind, ident), None)
        return True

    def flush(self) -> int:
        """One try at every kept write; returns how many are still kept."""
        with self._lock:
            kept = list(self._kept.items())
        for (kind, ident), doc in kept:
            try:
                self.store.save(kind, ident, doc)
            except StoreUnavailable:
                break  # Redis is still away: the others would fail too
            with self._lock:
                if self._kept.get((kind, ident)) is doc:
                    del self._kept[(kind, ident)]
            logger.info("%s %s: its final state (%s) is stored now", kind, ident, doc.get("status"))
        with self._lock:
            return len(self._kept)

    def stopping(self) -> None:
        if self._deadline is None:
            self._deadline = time.monotonic() + self.retry_s


class Heartbeat:
    """This replica's lease in Redis (``{prefix}:replica:{id}``, TTL ``lease_s``),
    renewed by a thread every third of ``lease_s``. Every beat also writes the final
    states :class:`FinalWrites` kept, and marks ``interrupted`` the running records of
    replicas whose lease is gone (the first beat runs at start: a restarted replica
    ends the records of the one it replaces once that one's lease has expired)."""

    def __init__(self, store: EpisodeStore, replica: str, lease_s: float, finals: FinalWrites,
                 live: Any = lambda: []) -> None:
        self.store = store
        self.replica = replica
        self.lease_s = lease_s
        self.finals = finals
        self.live = live  # () -> [(kind, id, doc)]: the records this replica runs that no step rewrites
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._beats = 0
        self._failing = False

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="heartbeat", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            self.beat()
            self._stop.wait(self.lease_s / 3)

    def beat(self) -> None:
        try:
            held = self.store.renew_lease(self.replica, self.lease_s)
            if not held and self._beats:  # lapsed: Redis was away longer than the lease
                logger.warning("the lease of replica %s had lapsed; listing its running records again", self.replica)
                for kind, ident, doc in self.live():  # undo a peer's "interrupted", unless it resumed the record
                    self.store.replace_if(kind, ident, {"replica": self.replica}, doc)
            self._beats += 1
            self.finals.flush()
            for kind, ident, replica in self.store.orphans(exclude=self.replica):
                reason = (f"Interrupted: the orchestrator replica {replica} stopped while this was running "
                          "(its lease expired)")
                if self.store.mark_interrupted(kind, ident, replica, reason) is not None:
                    logger.warning("%s %s of replica %s marked interrupted: its lease expired", kind, ident, replica)
            if self._failing:
                logger.info("replica %s reaches Redis again", self.replica)
            self._failing = False
        except StoreUnavailable as exc:
            if not self._failing:
                logger.warning("replica %s: heartbeat failed (retried every %.1f s): %s", self.replica,
                               self.lease_s / 3, exc)
            self._failing = True
        except Exception:  # never let the thread die: without beats the lease lapses and peers end our records
            logger.exception("replica %s: heartbeat failed", self.replica)

    def stop(self) -> None:
        """Stop beating; write what is kept and give the lease back (peers then end at
        once any record this replica could not store the end of)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(max(10.0, self.lease_s))
        try:
            self.finals.flush()
            self.store.release_lease(self.replica)
        except StoreUnavailable as exc:
            logger.warning("replica %s could not give its lease back (%s); it expires within %.0f s", self.replica,
                           exc, self.lease_s)


class _StopGuard:
    """A client whose every call first checks that the replica is not shutting down,
    so a long episode (MCTS, a big evaluation) stops at its next service call."""

    def __init__(self, target: Any, stopping: threading.Event) -> None:
        self._target = target
        self._stopping = stopping

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._target, name)
        if not callable(attr):
            return attr

        def guarded(*args: Any, **kwargs: Any) -> Any:
            if self._stopping.is_set():
                raise Cancelled("the orchestrator replica shut down while this was running")
            return attr(*args, **kwargs)

        return guarded


class Services:
    """The role clients of this replica (shared by its episodes) and the planners
    built from them."""

    def __init__(self, settings: OrchestratorSettings, sim: SimClient | None = None,
                 policy: PolicyClient | None = None, dynamics: Any | None = None,
                 metrics: CallMetrics | None = None) -> None:
        self.settings = settings
        # every role over HTTP (no model in an API process); no dynamics URL: reflect-diffusion is unavailable
        self._roles = Roles(RoleSources(sim_urls=tuple(settings.sim_urls), vlm_urls=(settings.vlm_url,),
                                        dynamics_urls=(settings.dynamics_url,) if settings.dynamics_url else (),
                                        in_process=frozenset(),
                                        call_options={**settings.client_options(), "metrics": metrics}),
                            sim=sim, policy=policy, dynamics=dynamics)
        self.sim = self._roles.sim()
        self.policy = self._roles.policy()
        self.dynamics = self._roles.dynamics() if self._roles.available("dynamics") else None
        self._zero_shot: Any | None = None
        self.stopping = threading.Event()

    def zero_shot(self) -> Any:
        """The zero-shot endpoint settings: ``REFLECTVLM_ZERO_SHOT_*``, with this
        orchestrator's ``zero_shot_url`` / ``zero_shot_model`` on top when set; with no
        URL anywhere, the vlm_server this orchestrator uses (``<vlm_url>/v1``)."""
        if self._zero_shot is None:
            from .settings import ZeroShotSettings

            overrides: dict[str, Any] = {}
            if self.settings.zero_shot_url or env_var(ZeroShotSettings, "base_url") not in {
                k.upper() for k in os.environ
            }:
                overrides["base_url"] = self.settings.zero_shot_base_url()
            if self.settings.zero_shot_model:
                overrides["model"] = self.settings.zero_shot_model
            self._zero_shot = load_settings(ZeroShotSettings, **overrides)
        return self._zero_shot

    def check_mode(self, mode: str) -> None:
        """422 for an unknown mode, or one whose services this replica lacks."""
        cls = PLANNERS.get(mode)
        if cls is None:
            valid = sorted(PLANNERS)
            raise ClientError(422, f"unknown mode {mode!r}; registered modes: {', '.join(valid)}",
                              {"got": mode, "valid": valid})
        if "dynamics" in getattr(cls, "needs", ()) and self.dynamics is None:
            raise ClientError(422, f"mode {mode!r} needs the dynamics server, and this orchestrator has none "
                                   "(set REFLECTVLM_ORCH_DYNAMICS_URL)")

    def planner(self, mode: str, horizon: int = DEFAULT_HORIZON, mcts_iterations: int | None = None, seed: int = 0,
                sim: Any | None = None, reflect_rounds: int = 1, avoid_refused: bool = False) -> Planner:
        guard = self.stopping
        deps: dict[str, Any] = {
            "sim": _StopGuard(sim if sim is not None else self.sim, guard),
            "policy": _StopGuard(self.policy, guard),
            "horizon": horizon,
            "reflect_rounds": reflect_rounds,
            "avoid_refused": avoid_refused,
            "seed": seed,
        }
        if self.dynamics is not None:
            deps["dynamics"] = _StopGuard(self.dynamics, guard)
        needs = getattr(PLANNERS.get(mode), "needs", frozenset())
        if "zero_shot" in needs or mode == "zero-shot":
            deps["zero_shot"] = self.zero_shot()
        if mcts_iterations is not None:
            deps["iterations"] = mcts_iterations
        return create_planner(mode, **deps)

    def close(self) -> None:
        self._roles.close()


_EXPECTED_FAILURES = (Cancelled, StoreUnavailable, ServiceError)  # logged without a traceback


def _reason(exc: BaseException) -> str:
    return f"{type(exc).__name__}: {exc}"


class EpisodeRunner:
    """Runs episodes in a bounded thread pool, storing the record after every step."""

    def __init__(self, store: EpisodeStore, services: Services, workers: int, max_pending: int,
                 on_finish: Any | None = None, *, replica: str = REPLICA, finals: FinalWrites | None = None) -> None:
        self.store = store
        self.services = services
        self.max_pending = max_pending
        self.replica = replica
        self.finals = finals or FinalWrites(store, services.settings.final_write_retry_s)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="episode")
        self._lock = threading.Lock()
        self.pending = 0
        self.running = 0
        self._on_finish = on_finish or (lambda mode, status: None)

    def submit(self, req: EpisodeRequest) -> dict:
        self.services.check_mode(req.mode)
        if req.max_steps > self.services.settings.max_steps_limit:
            raise ClientError(422, f"max_steps must be at most {self.services.settings.max_steps_limit}, "
                                   f"got {req.max_steps}")
        with self._lock:
            if self.pending >= self.max_pending:
                raise Busy(f"{self.pending} episodes are waiting on this replica (at most {self.max_pending}); "
                           "retry later")
            self.pending += 1
        try:
            episode_id = new_id()
            doc = {
                "episode_id": episode_id,
                "status": "running",
                "mode": req.mode,
                "task": req.task.model_dump(),
                "init_seed": req.init_seed,
                "request": req.model_dump(exclude={"task", "init_seed", "mode"}),
                "success": False,
                "steps": [],
                "num_steps": 0,
                "reason": None,
                "model_versions": {},
                "created_at": now(),
                "started_at": None,
                "finished_at": None,
                "updated_at": now(),
                "replica": self.replica,
                "request_id": get_request_id(),
            }
            self.store.save_episode(episode_id, doc)  # Redis down: a 503 before anything is queued
            ctx = contextvars.copy_context()  # the POST's request id follows into the service calls
            self._pool.submit(ctx.run, self._run, episode_id, req, doc)
        except BaseException:
            with self._lock:
                self.pending -= 1
            raise
        return doc

    def _run(self, episode_id: str, req: EpisodeRequest, doc: dict) -> None:
        with self._lock:
            self.pending -= 1
            self.running += 1
        last: dict = {}
        planner = None
        try:
            if self.services.stopping.is_set():
                raise Cancelled("the orchestrator replica shut down before the episode started")
            doc["started_at"] = now()
            self.store.save_episode(episode_id, doc)
            planner = self.services.planner(req.mode, req.horizon, req.mcts_iterations, req.seed,
                                            reflect_rounds=req.reflect_rounds, avoid_refused=req.avoid_refused)

            def on_step(record: Any) -> None:
                last.update(record.to_json())
                self.store.save_episode(episode_id, {**doc, **last, "status": "running", "updated_at": now()})
                if self.services.stopping.is_set():
                    raise Cancelled("the orchestrator replica shut down mid-episode")

            record = run_episode(self.services.sim, planner, req.task, req.init_seed, max_steps=req.max_steps,
                                 frames=self.store.frames(episode_id), on_step=on_step)
            final = {**doc, **record.to_json(), "status": "completed"}
        except Exception as exc:  # the planner or a service failed: recorded, never dropped
            logger.warning("episode %s failed: %s", episode_id, _reason(exc),
                           exc_info=not isinstance(exc, _EXPECTED_FAILURES))
            final = {**doc, **last, "status": "failed", "reason": _reason(exc)}
        finally:
            close = getattr(planner, "close", None)  # planners with a connection of their own (zero-shot)
            if close is not None:
                try:
                    close()
                except Exception:
                    logger.warning("closing the %s planner failed", req.mode, exc_info=True)
        final.update(finished_at=now(), updated_at=now())
        try:
            self.finals.write("episode", episode_id, final)  # retried through an outage, never dropped
        finally:
            with self._lock:
                self.running -= 1
            self._on_finish(req.mode, final["status"])

    def shutdown(self) -> None:
        """Stop taking work; queued episodes are recorded failed, running ones stop at their next call."""
        self.services.stopping.set()
        self._pool.shutdown(wait=True)


class EvaluationRunner:
    """Runs :func:`orchestrator.evaluate.evaluate` in the background into a run
    directory under ``runs_dir``; status and summary go to the store. A stop (the
    replica shutting down) ends it ``interrupted`` with the summary of what finished;
    :meth:`resume` runs the rest."""

    def __init__(self, store: EpisodeStore, services: Services, workers: int, runs_dir: Path, *,
                 replica: str = REPLICA, finals: FinalWrites | None = None) -> None:
        self.store = store
        self.services = services
        self.runs_dir = runs_dir
        self.replica = replica
        self.finals = finals or FinalWrites(store, services.settings.final_write_retry_s)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="evaluation")
        self._live: dict[str, dict] = {}  # evaluation id -> its running record (queued or running here)
        self._lock = threading.Lock()

    def submit(self, req: EvaluationRequest) -> dict:
        from services.sim_worker.assembly.tasksets import EVAL_INIT_SEEDS, task_set_size

        for mode in req.modes:
            self.services.check_mode(mode)
        try:
            size = task_set_size(req.tasks)
        except ValueError as exc:
            raise ClientError(422, str(exc), {"got": req.tasks}) from exc
        if req.seeds > len(EVAL_INIT_SEEDS):
            raise ClientError(422, f"seeds must be 1..{len(EVAL_INIT_SEEDS)}, got {req.seeds}")
        tasks = min(size, req.limit) if req.limit else size
        episodes, most = tasks * req.seeds * len(req.modes), self.services.settings.max_evaluation_episodes
        if episodes > most:  # refused before the task set is built: its size alone can exhaust the replica
            raise ClientError(422, f"an evaluation runs at most {most} episodes "
                                   f"({env_var(OrchestratorSettings, 'max_evaluation_episodes')}); this one asks for "
                                   f"{episodes} ({tasks} tasks x {req.seeds} seeds x {len(req.modes)} modes): "
                                   "narrow the task set or give a limit", {"got": episodes, "most": most})
        limit = self.services.settings.max_steps_limit
        if req.max_steps > limit:
            raise ClientError(422, f"max_steps must be at most {limit}, got {req.max_steps}")
        init_seeds = list(EVAL_INIT_SEEDS[: req.seeds])
        evaluation_id = new_id()
        run_dir = self.runs_dir / "evaluations" / evaluation_id
        doc = {
            "evaluation_id": evaluation_id,
            "status": "running",
            "request": req.model_dump(),
            "task_seeds": None,  # built by the evaluation's thread (an eval<N> set costs CPU), not by the request
            "init_seeds": init_seeds,
            "episodes_total": episodes,
            "run_dir": str(run_dir),
            "summary": None,
            "reason": None,
            "created_at": now(),
            "started_at": None,
            "finished_at": None,
            "replica": self.replica,
            "request_id": get_request_id(),
        }
        self.store.save_evaluation(evaluation_id, doc)
        self._start(evaluation_id, req, doc, None, init_seeds, run_dir)
        return doc

    def resume(self, evaluation_id: str) -> dict | None:
        """Run again, into its run directory, an evaluation that ended ``interrupted``
        or ``failed`` (or is ``running`` on a replica whose lease is gone): its finished
        episodes are skipped. ``None`` for an unknown id; 409 while it runs, once it
        completed, or when another resume took it first."""
        doc = self.store.get_evaluation(evaluation_id)
        if doc is None:
            return None
        status, owner = doc.get("status"), doc.get("replica")
        if status == "completed":
            raise ClientError(409, f"evaluation {evaluation_id!r} is completed: nothing to resume",
                              {"status": status})
        if status == "running" and (owner == self.replica or not owner or self.store.lease_held(owner)):
            raise ClientError(409, f"evaluation {evaluation_id!r} is running on replica {owner}; resume it once "
                                   "it is interrupted or failed", {"status": status, "replica": owner})
        try:
            req = EvaluationRequest.model_validate(doc["request"])
            task_seeds = None if doc.get("task_seeds") is None else list(doc["task_seeds"])
            init_seeds, run_dir = list(doc["init_seeds"]), Path(doc["run_dir"])
        except (KeyError, TypeError, ValidationError) as exc:
            raise ClientError(409, f"evaluation {evaluation_id!r} cannot be resumed: its stored request is not one "
                                   f"this orchestrator takes ({exc})") from exc
        for mode in req.modes:
            self.services.check_mode(mode)
        resumed = {**doc, "status": "running", "summary": None, "reason": None, "finished_at": None,
                   "replica": self.replica, "resumes": int(doc.get("resumes") or 0) + 1, "resumed_at": now(),
                   "request_id": get_request_id()}
        if not self.store.replace_if("evaluation", evaluation_id, {"status": status, "replica": owner}, resumed):
            raise ClientError(409, f"evaluation {evaluation_id!r} changed while it was being resumed "
                                   "(resumed elsewhere?); read it again")
        logger.info("evaluation %s resumed (was %s on replica %s) into %s", evaluation_id, status, owner, run_dir)
        self._start(evaluation_id, req, resumed, task_seeds, init_seeds, run_dir)
        return resumed

    def live(self) -> list[tuple[str, str, dict]]:
        """``(kind, id, record)`` of the evaluations queued or running here (for :class:`Heartbeat`)."""
        with self._lock:
            return [("evaluation", ident, dict(doc)) for ident, doc in self._live.items()]

    def _start(self, evaluation_id: str, req: EvaluationRequest, doc: dict, task_seeds: list[int] | None,
               init_seeds: list[int], run_dir: Path) -> None:
        with self._lock:
            self._live[evaluation_id] = doc
        ctx = contextvars.copy_context()
        self._pool.submit(ctx.run, self._run, evaluation_id, req, doc, task_seeds, init_seeds, run_dir)

    def _make_sim(self) -> Any:
        """The simulator for an evaluation worker thread: the replica's shared client
        (thread-safe; HTTP round robin over the sim replicas), guarded for shutdown."""
        return _StopGuard(self.services.sim, self.services.stopping)

    def _run(self, evaluation_id: str, req: EvaluationRequest, doc: dict, task_seeds: list[int] | None,
             init_seeds: list[int], run_dir: Path) -> None:
        from services.sim_worker.assembly.tasksets import task_set

        from .evaluate import evaluate

        stopping = self.services.stopping
        try:
            if stopping.is_set():
                raise Cancelled("the orchestrator replica shut down before the evaluation started")
            doc["started_at"] = doc.get("started_at") or now()
            if task_seeds is None:  # the request was sized when it came; the set is built here
                task_seeds = doc["task_seeds"] = task_set(req.tasks, req.limit)
            self.store.save_evaluation(evaluation_id, doc)
            # a stop schedules no new episode and cuts the running ones (the clients' guard): none is a result
            options: dict[str, Any] = {"concurrency": req.concurrency, "max_steps": req.max_steps,
                                       "progress": False, "stop": stopping}
            if "filmstrips" in inspect.signature(evaluate).parameters:
                options["filmstrips"] = req.filmstrips
            if req.video and "video" in inspect.signature(evaluate).parameters:
                options["video"] = True
            if "tasks_label" in inspect.signature(evaluate).parameters:
                options["tasks_label"] = req.tasks + (f" (first {req.limit})" if req.limit else "")
            summary = evaluate(
                req.modes, task_seeds, init_seeds,
                lambda mode: self.services.planner(mode, req.horizon, req.mcts_iterations, sim=self._make_sim(),
                                                   reflect_rounds=req.reflect_rounds, avoid_refused=req.avoid_refused),
                self._make_sim, run_dir, **options,
            )
            if summary.get("stopped"):
                finished = sum(m["episodes"] for m in summary["modes"].values())
                final = {**doc, "status": "interrupted", "summary": summary, "reason": _reason(Cancelled(
                    f"the orchestrator replica {self.replica} shut down during the evaluation; {finished} of "
                    f"{doc['episodes_total']} episodes are finished (in {run_dir}); "
                    f"POST /v1/evaluations/{evaluation_id}/resume runs the rest"))}
            else:
                final = {**doc, "status": "completed", "summary": summary}
        except Exception as exc:
            if stopping.is_set():  # cut before it started or while it ran: resumable, not a failure
                final = {**doc, "status": "interrupted",
                         "reason": f"{_reason(exc)}; POST /v1/evaluations/{evaluation_id}/resume runs it"}
            else:
                logger.warning("evaluation %s failed: %s", evaluation_id, _reason(exc),
                               exc_info=not isinstance(exc, _EXPECTED_FAILURES))
                final = {**doc, "status": "failed", "reason": _reason(exc)}
        final["finished_at"] = now()
        try:
            self.finals.write("evaluation", evaluation_id, final)  # retried through an outage, never dropped
        finally:
            with self._lock:
                self._live.pop(evaluation_id, None)

    def shutdown(self) -> None:
        """Stop: queued evaluations are recorded interrupted, running ones stop scheduling
        episodes, cut those running and record what finished (within seconds)."""
        self.services.stopping.set()
        self._pool.shutdown(wait=True)


# --- the app ------------------------------------------------------------------


def create_orchestrator_app(
    settings: OrchestratorSettings | None = None,
    *,
    store: EpisodeStore | None = None,
    sim: SimClient | None = None,
    policy: PolicyClient | None = None,
) -> FastAPI:
    """The orchestrator app. ``sim`` and ``policy`` replace the HTTP clients built
    from ``settings`` (e.g. an in-process ``Simulator`` in tests)."""
    settings = settings or load_settings(OrchestratorSettings)
    store = store or EpisodeStore.from_settings(settings)

    @asynccontextmanager
    async def lifespan(_app: FastAPI):
        heartbeat.start()  # its first beat ends the records of replicas that died
        yield
        finals.stopping()  # the final writes of the shutdown share one bounded retry window
        services.stopping.set()
        await asyncio.to_thread(episodes.shutdown)
        await asyncio.to_thread(evaluations.shutdown)
        await asyncio.to_thread(heartbeat.stop)
        services.close()
        store.close()

    def ready() -> bool:
        try:
            store.ping()
        except StoreUnavailable as exc:
            raise NotReady(str(exc)) from exc
        return True

    app = create_app("ReflectVLM orchestrator", VERSION, settings=settings, ready_check=ready, lifespan=lifespan)
    registry = app.state.registry
    services = Services(settings, sim=sim, policy=policy, metrics=CallMetrics(registry))
    registry.register(QueueCollector(load_settings(WorkerSettings)))  # the queue POST /v1/dagger/runs fills
    finished = Counter("reflectvlm_orch_episodes_total", "episodes finished, by mode and status",
                       ["mode", "status"], registry=registry)
    Gauge("reflectvlm_orch_episodes_running", "episodes running on this replica",
          registry=registry).set_function(lambda: episodes.running)
    Gauge("reflectvlm_orch_episodes_queued", "episodes waiting for a worker on this replica",
          registry=registry).set_function(lambda: episodes.pending)

    replica = replica_id()
    finals = FinalWrites(store, settings.final_write_retry_s)
    episodes = EpisodeRunner(store, services, settings.episode_workers, settings.max_pending_episodes,
                             on_finish=lambda mode, status: finished.labels(mode, status).inc(),
                             replica=replica, finals=finals)
    evaluations = EvaluationRunner(store, services, settings.evaluation_workers, settings.runs_path(),
                                   replica=replica, finals=finals)
    heartbeat = Heartbeat(store, replica, settings.replica_lease_s, finals, live=evaluations.live)

    @app.exception_handler(StoreUnavailable)
    async def _store_unavailable(_request: Request, exc: StoreUnavailable) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=503, headers={"Retry-After": "1"})

    @app.exception_handler(Busy)
    async def _busy(_request: Request, exc: Busy) -> JSONResponse:
        return JSONResponse({"error": str(exc)}, status_code=503, headers={"Retry-After": "5"})

    def found(doc: dict | None, what: str, ident: str) -> dict:
        if doc is None:
            raise ClientError(404, f"no {what} {ident!r} (unknown, or its record expired)")
        return doc

    @app.post("/v1/episodes", response_model=EpisodeCreated, status_code=202, tags=["episodes"])
    def create_episode(req: EpisodeRequest) -> EpisodeCreated:
        """Start an episode in the background; poll ``GET /v1/episodes/{id}``."""
        doc = episodes.submit(req)
        return EpisodeCreated(episode_id=doc["episode_id"], status=doc["status"])

    @app.get("/v1/episodes/{episode_id}", tags=["episodes"])
    def get_episode(episode_id: str) -> JSONResponse:
        """The episode record, as stored after its latest step."""
        return JSONResponse(found(store.get_episode(episode_id), "episode", episode_id))

    @app.get("/v1/episodes/{episode_id}/filmstrip.png", tags=["episodes"],
             responses={200: {"content": {"image/png": {}}}})
    def get_filmstrip(episode_id: str) -> Response:
        """The episode drawn as a filmstrip (goal, frames, actions, imagined futures)."""
        record = found(store.get_episode(episode_id), "episode", episode_id)
        frames = store.frames(episode_id)
        if frames.get("goal") is None:
            raise ClientError(404, f"episode {episode_id!r} has no frames (not started yet, or they expired)")
        from .filmstrip import render_filmstrip

        return Response(render_filmstrip(record, frames), media_type="image/png")

    @app.get("/v1/episodes/{episode_id}/video.mp4", tags=["episodes"],
             responses={200: {"content": {"video/mp4": {}}},
                        404: {"description": "no such episode, or it has no frames (not started yet, or expired)"}})
    def get_video(episode_id: str, fps: Annotated[float, Query(ge=MIN_FPS, le=MAX_FPS, description="steps per second")]
                  = DEFAULT_FPS) -> Response:
        """The episode as an H.264 MP4, one frame per step: the goal, the observation, the
        imagined future, and the step's action, refusal and revision as a caption."""
        record = found(store.get_episode(episode_id), "episode", episode_id)
        try:
            video = render_video(record, store.frames(episode_id), fps)
        except NoFramesError as exc:
            raise ClientError(404, f"episode {episode_id!r}: {exc}") from exc
        return Response(video, media_type="video/mp4")

    @app.post("/v1/evaluations", response_model=EvaluationCreated, status_code=202, tags=["evaluations"])
    def create_evaluation(req: EvaluationRequest) -> EvaluationCreated:
        """Start a batch evaluation in the background; poll ``GET /v1/evaluations/{id}``."""
        doc = evaluations.submit(req)
        return EvaluationCreated(evaluation_id=doc["evaluation_id"], status=doc["status"], run_dir=doc["run_dir"])

    @app.get("/v1/evaluations/{evaluation_id}", tags=["evaluations"])
    def get_evaluation(evaluation_id: str) -> JSONResponse:
        """The evaluation's status and, when completed (or interrupted), its summary."""
        return JSONResponse(found(store.get_evaluation(evaluation_id), "evaluation", evaluation_id))

    @app.post("/v1/evaluations/{evaluation_id}/resume", response_model=EvaluationCreated, status_code=202,
              tags=["evaluations"], responses={
                  404: {"description": "no such evaluation (unknown, or its record expired)"},
                  409: {"description": "it is running (on a replica that holds its lease), completed, or its "
                                       "stored request is no longer valid"}})
    def resume_evaluation(evaluation_id: str) -> EvaluationCreated:
        """Resume an evaluation that ended ``interrupted`` (its replica was stopped, or died
        and a live replica marked it once the dead one's lease expired) or ``failed``: the
        same request runs again on this replica, into the same run directory, where the
        episodes already completed in ``results.jsonl`` are kept and skipped, so each
        episode ends up there once. Poll ``GET /v1/evaluations/{id}`` (``resumes`` counts
        the resumptions)."""
        doc = found(evaluations.resume(evaluation_id), "evaluation", evaluation_id)
        return EvaluationCreated(evaluation_id=evaluation_id, status=doc["status"], run_dir=doc["run_dir"])

    # a run's workers, reloads and evaluations call the services with this replica's token
    # unless the worker settings name their own
    worker_token = env_var(WorkerSettings, "service_auth_token")
    dagger_env = ({worker_token: settings.service_token()}
                  if settings.service_auth_token and not os.environ.get(worker_token) else {})
    dagger_runs = DaggerRunner(settings.runs_path() / "dagger", extra_env=dagger_env)

    @app.post("/v1/dagger/runs", status_code=202, tags=["dagger"], responses={
        409: {"description": "a run of that name is running, or exists with other settings"}})
    def create_dagger_run(req: DaggerRunRequest) -> JSONResponse:
        """Start (or resume) a DAgger run as a `reflectvlm dagger` process; poll ``GET /v1/dagger/runs/{id}``."""
        return JSONResponse(dagger_runs.submit(req), status_code=202)

    @app.post("/v1/dagger/runs/{run_id}/evaluations", status_code=202, tags=["dagger"], responses={
        409: {"description": "the run, or an evaluation of it, is running"}})
    def add_dagger_evaluation(run_id: str, req: DaggerEvalRequest) -> JSONResponse:
        """Evaluate finished iterations of a stopped run again (`reflectvlm dagger-eval` as a
        process): more modes, tasks or seeds; the run's table grows. Poll ``GET /v1/dagger/runs/{id}``."""
        return JSONResponse(found(dagger_runs.add_evaluation(run_id, req), "DAgger run", run_id), status_code=202)

    @app.get("/v1/dagger/runs/{run_id}", tags=["dagger"])
    def get_dagger_run(run_id: str) -> JSONResponse:
        """The run's status, its iterations' finished phases and its table."""
        return JSONResponse(found(dagger_runs.get(run_id), "DAgger run", run_id))

    from .viewer.app import training_runs_under
    from .viewer.catalog import StoreCatalog
    from .viewer.pages import viewer_router

    dagger_dir = settings.runs_path() / "dagger"
    app.include_router(viewer_router(StoreCatalog(store), title="ReflectVLM orchestrator", training=lambda: (
        training_runs_under(dagger_dir) if dagger_dir.is_dir() else [])))

    app.state.store = store
    app.state.services = services
    app.state.episodes = episodes
    app.state.evaluations = evaluations
    app.state.heartbeat = heartbeat
    app.state.replica = replica
    return app


def app_from_env() -> FastAPI:
    """Factory for ``uvicorn --factory`` (several worker processes)."""
    return create_orchestrator_app()


__all__ = [
    "EpisodeRequest",
    "EpisodeRunner",
    "EvaluationRequest",
    "EvaluationRunner",
    "FinalWrites",
    "Heartbeat",
    "Services",
    "app_from_env",
    "replica_id",
    "create_orchestrator_app",
]
