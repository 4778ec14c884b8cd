"""The labelled episode: the one loop behind ``reflectvlm collect``,
``collect-transitions`` and DAgger's rollouts. A :class:`Chooser` picks the action
executed at each state (the expert, a noisy or hasty expert, or DAgger's mix of the
learner and the expert); every state is labelled with the expert's decision either
way. Per episode::

    OUT/frames/{task}_{init}/goal.png, 000.png (initial), 001.png ... (after each step)
    OUT/episodes/{task}_{init}.json   (written last, atomically: it marks the episode done)

Also here: running many episodes in spawned worker processes, each with its own
simulator (MuJoCo and its EGL context are never shared across processes or threads),
with one stats type for what a run did.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import random
import shutil
import signal
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import dataclass, field
from multiprocessing import util as mp_util
from pathlib import Path
from typing import Any, Protocol

from tqdm import tqdm

from services.common.actions import DONE, format_action, legal_actions, parse_action
from services.common.schemas import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE, ExpertResponse, ImagePayload, TaskSpec

from ..clients import SimClient
from ..episode import MAX_STEPS
from .files import png_bytes, write_json

EPISODES_DIR = "episodes"
FRAMES_DIR = "frames"
GOAL_FRAME = "goal.png"
EPISODE_FORMAT_VERSION = 1


# ----------------------------------------------------------------------------- keys


@dataclass(frozen=True, order=True)
class EpisodeKey:
    """One episode: a board seed and an initial-state seed."""

    task_seed: int
    init_seed: int

    @property
    def name(self) -> str:
        return f"{self.task_seed}_{self.init_seed}"

    def json_path(self, out_dir: Path) -> Path:
        return out_dir / EPISODES_DIR / f"{self.name}.json"

    def frames_path(self, out_dir: Path) -> Path:
        return out_dir / FRAMES_DIR / self.name


def frame_name(t: int) -> str:
    """File name of frame t: the observation before action t (frame 0 is the reset image)."""
    return f"{t:03d}.png"


def pending(keys: Iterable[EpisodeKey], out_dir: Path) -> list[EpisodeKey]:
    """The keys whose episode JSON does not exist yet (an episode with a JSON is complete)."""
    return [k for k in keys if not k.json_path(out_dir).exists()]


# -------------------------------------------------------------------------- choosers


@dataclass(frozen=True)
class StepView:
    """What a chooser may look at besides the expert's decision: the policy's inputs."""

    goal_image: ImagePayload
    image: ImagePayload
    history: list[str]  # every action executed so far
    colors: list[str]


@dataclass(frozen=True)
class Choice:
    """The action to execute, and what the step record keeps about how it was chosen."""

    action: str
    fields: dict[str, Any] = field(default_factory=dict)  # recorded after the expert's label


class Chooser(Protocol):
    """Chooses the action executed at a state; the expert's decision (the label) is at hand."""

    name: str

    def choose(self, expert: ExpertResponse, view: StepView) -> Choice: ...

    def summary(self, steps: list[dict]) -> dict[str, Any]:
        """Fields of the episode record the chooser adds (after ``num_steps``)."""
        ...

    def timings(self) -> dict[str, float]:
        """Seconds it spent by component (e.g. ``vlm_s``), beside the simulator's."""
        ...


class ExpertDriven:
    """A chooser that needs only the expert's decision: ``act(expert) -> action``."""

    name = "expert"

    def act(self, expert: ExpertResponse) -> str:
        return expert.action

    def choose(self, expert: ExpertResponse, view: StepView) -> Choice:
        return Choice(self.act(expert))

    def summary(self, steps: list[dict]) -> dict[str, Any]:
        return {}

    def timings(self) -> dict[str, float]:
        return {}


class ExpertPolicy(ExpertDriven):
    """Executes the oracle's action (behaviour-cloning data)."""


class NoisyExpertPolicy(ExpertDriven):
    """The expert's action, replaced with probability ``p`` by a uniformly random
    legal action (never ``done``) of the board's colours; seeded. Every state is still
    labelled with the expert's action, so the data shows states off the expert's path
    and how to recover from them, and its reflect examples hold plans whose first
    action is wrong beside the future they lead to: what reflection learns to revise
    (paper Fig. 2 relabels the policy's own trajectories the same way)."""

    def __init__(self, p: float, seed: str | int):
        self.p = p
        self.name = f"noisy-expert(p={p:g})"
        self._rng = random.Random(seed)

    def act(self, expert: ExpertResponse) -> str:
        if self._rng.random() < self.p:
            colors = sorted(expert.piece_status)
            return self._rng.choice([a for a in legal_actions(colors) if a != DONE])
        return expert.action


class HastyExpertPolicy(ExpertDriven):
    """The expert, except that where it picks up a piece, with probability ``p`` it
    picks up instead a piece whose predecessor is not in yet (BLOCKED_P), stands it up
    if it lies, and inserts it; seeded. This is the learned policy's commonest mistake
    (issue 17: 255 of the 267 wrong pick-ups of run 4 while a piece was ready); the
    piece then sits in the board blocking its predecessor, so the data holds what
    random noise rarely reaches: the removal states (BAD_B) and the way out of them,
    every state labelled by the expert."""

    def __init__(self, p: float, seed: str | int):
        self.p = p
        self.name = f"hasty-expert(p={p:g})"
        self._rng = random.Random(seed)
        self._rushed: str | None = None  # the blocked piece picked up, until it is inserted

    def act(self, expert: ExpertResponse) -> str:
        if self._rushed is not None:
            facts = expert.piece_facts[self._rushed]
            if facts.held:
                return format_action("insert" if facts.upright else "reorient", self._rushed)
            self._rushed = None  # inserted, or the grasp failed
        if parse_action(expert.action).verb == "pick up":
            blocked = sorted(color for color, status in expert.piece_status.items() if status == "BLOCKED_P")
            if blocked and self._rng.random() < self.p:
                self._rushed = self._rng.choice(blocked)
                return format_action("pick up", self._rushed)
        return expert.action


# name -> (noise, seed) -> the policy of one episode
POLICIES: dict[str, Callable[[float, str], ExpertDriven]] = {
    "expert": lambda noise, seed: ExpertPolicy(),
    "noisy-expert": NoisyExpertPolicy,
    "hasty-expert": HastyExpertPolicy,
}


# --------------------------------------------------------------------------- episode


def run_labelled_episode(sim: SimClient, chooser: Chooser, key: EpisodeKey, out_dir: Path, image_size: int = 224,
                         max_steps: int = MAX_STEPS, step_delay_s: float = 0.0,
                         extra: dict[str, Any] | None = None) -> dict:
    """Roll out one episode: its frames, then its JSON record (last, atomically); the
    record is returned. ``extra`` fields close the record (e.g. DAgger's checkpoint)."""
    started = time.perf_counter()
    frames = key.frames_path(out_dir)
    shutil.rmtree(frames, ignore_errors=True)  # leftovers of an interrupted run
    frames.mkdir(parents=True)
    task = TaskSpec(seed=key.task_seed)
    size = (image_size, image_size)
    timings = {"sim_s": 0.0, "expert_s": 0.0}

    def timed(component: str, fn, *args):
        tick = time.perf_counter()
        try:
            return fn(*args)
        finally:
            timings[component] += time.perf_counter() - tick

    reset = timed("sim_s", sim.reset, task, key.init_seed, size)
    (frames / GOAL_FRAME).write_bytes(png_bytes(reset.goal_image))
    (frames / frame_name(0)).write_bytes(png_bytes(reset.image))
    state, image, success = reset.state, reset.image, False
    history: list[str] = []
    steps: list[dict] = []
    for t in range(max_steps):
        expert = timed("expert_s", sim.expert, task, state)  # a*_t, the label of the state of frame t
        choice = chooser.choose(expert, StepView(reset.goal_image, image, history, list(reset.colors)))
        result = timed("sim_s", sim.step, task, state, choice.action, size)
        (frames / frame_name(t + 1)).write_bytes(png_bytes(result.image))
        steps.append({
            "t": t,
            "action": choice.action,
            "expert_action": expert.action,
            "acceptable": list(expert.acceptable),
            **choice.fields,
            "executed": result.executed,
            "reason": result.reason,
            "task_status": expert.task_status,
            "piece_status": dict(expert.piece_status),
            # the perception labels: they train and score the readers (pretrain-*, eval-vlm --true-readings)
            "piece_facts": {color: facts.model_dump() for color, facts in expert.piece_facts.items()},
        })
        history.append(choice.action)
        state, image, success = result.state, result.image, result.success
        if step_delay_s:
            time.sleep(step_delay_s)
        if success or choice.action == DONE:
            break
    timings.update(chooser.timings())
    timings["wall_s"] = time.perf_counter() - started
    record = {
        "version": EPISODE_FORMAT_VERSION,
        "name": key.name,
        "task": task.model_dump(),
        "init_seed": key.init_seed,
        "colors": list(reset.colors),
        "policy": chooser.name,
        "image_size": list(size),
        "max_steps": max_steps,
        "frames_dir": f"{FRAMES_DIR}/{key.name}",
        "steps": steps,
        "success": success,
        "num_steps": len(steps),
        **chooser.summary(steps),
        **(extra or {}),
        "timings": {k: round(v, 4) for k, v in timings.items()},
    }
    path = key.json_path(out_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json(path, record)
    return record


# ---------------------------------------------------------------- worker processes


def check_run(inits: int, limit: int, workers: int, max_steps: int, image_size: int,
              more: Sequence[tuple[bool, str]] = ()) -> None:
    """The checks every collection request makes, then ``more``: a ValueError with the first that fails."""
    checks = [
        (inits >= 1, f"inits must be >= 1, got {inits}"),
        (limit >= 0, f"limit must be >= 0 (0: no limit), got {limit}"),
        (workers >= 1, f"workers must be >= 1, got {workers}"),
        (1 <= max_steps <= MAX_STEPS, f"max_steps must be 1..{MAX_STEPS}, got {max_steps}"),
        (MIN_IMAGE_SIDE <= image_size <= MAX_IMAGE_SIDE,
         f"image_size must be {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE}, got {image_size}"),
        *more,
    ]
    for ok, message in checks:
        if not ok:
            raise ValueError(message)


@dataclass(frozen=True)
class EpisodeJob:
    """One episode for a worker process (small and picklable)."""

    key: EpisodeKey
    out_dir: Path  # where its JSON and frames go
    policy: str = "expert"  # a name in POLICIES
    noise: float = 0.0
    seed: str = ""  # the policy's seed
    tag: tuple[tuple[str, Any], ...] = ()  # what a failure report names beside the key (e.g. ("p", 0.5))


@dataclass
class EpisodeOutcome:
    """What a worker reports back for one episode (small and picklable)."""

    job: EpisodeJob
    steps: int = 0
    success: bool = False
    sim_s: float = 0.0
    expert_s: float = 0.0
    wall_s: float = 0.0
    error: str | None = None


@dataclass
class RunStats:
    """The episodes one invocation ran."""

    episodes_new: int = 0
    episodes_skipped: int = 0
    steps_new: int = 0
    successes_new: int = 0
    sim_s: float = 0.0
    expert_s: float = 0.0
    wall_s: float = 0.0
    failures: list[dict] = field(default_factory=list)
    episodes_unrun: int = 0  # not started: the run was stopped
    stopped: bool = False

    def add(self, outcome: EpisodeOutcome) -> None:
        if outcome.error is not None:
            key = outcome.job.key
            self.failures.append({"task": key.task_seed, "init_seed": key.init_seed, **dict(outcome.job.tag),
                                  "reason": outcome.error})
            return
        self.episodes_new += 1
        self.steps_new += outcome.steps
        self.successes_new += int(outcome.success)
        self.sim_s += outcome.sim_s
        self.expert_s += outcome.expert_s

    @property
    def steps_per_s(self) -> float:
        return self.steps_new / self.wall_s if self.wall_s > 0 else 0.0


_worker: dict[str, Any] = {}


def _init_worker(sim_urls: tuple[str, ...], image_size: int, max_steps: int,
                 sim_options: dict[str, Any] | None = None) -> None:
    """Runs once in each spawned worker: its own simulator, closed when the process exits."""
    from ..roles import Roles, RoleSources

    roles = Roles(RoleSources(sim_urls=sim_urls, in_process=frozenset({"sim"}), sim_cache_size=4,  # boards come once
                              sim_image_size=image_size, call_options=sim_options or {}))
    for sig in (signal.SIGINT, signal.SIGTERM):  # the parent stops the work (run_in_workers); no tracebacks here
        signal.signal(sig, signal.SIG_IGN)
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM})
    mp_util.Finalize(None, roles.close, exitpriority=10)  # runs before the interpreter's thread shutdown
    _worker.update(sim=roles.sim(), image_size=image_size, max_steps=max_steps)


def _run_job(job: EpisodeJob) -> EpisodeOutcome:
    started = time.perf_counter()
    try:
        chooser = POLICIES[job.policy](job.noise, job.seed)
        record = run_labelled_episode(_worker["sim"], chooser, job.key, job.out_dir, _worker["image_size"],
                                      _worker["max_steps"])
    except Exception as exc:  # one bad episode fails itself, not the batch; no JSON, so a rerun retries it
        return EpisodeOutcome(job, wall_s=time.perf_counter() - started, error=f"{type(exc).__name__}: {exc}")
    t = record["timings"]
    return EpisodeOutcome(job, record["num_steps"], record["success"], t["sim_s"], t["expert_s"], t["wall_s"])


def run_in_workers(jobs: Sequence[EpisodeJob], workers: int, image_size: int, max_steps: int,
                   sim_urls: Sequence[str] = (), sim_options: dict[str, Any] | None = None,
                   progress: bool = True, stop: threading.Event | None = None) -> RunStats:
    """Run ``jobs`` in ``workers`` spawned processes, one simulator each (an in-process
    one, or a client of ``sim_urls``); a tqdm bar over episodes.

    At most one job per worker is handed out at a time, so once ``stop`` is set no
    episode starts and the running ones finish (``stats.stopped``; the rest are
    ``episodes_unrun``). A KeyboardInterrupt here (a second Ctrl-C) kills the workers
    at once and is raised again: a cut episode leaves no JSON, so a rerun runs it. The
    workers ignore SIGINT and SIGTERM (a terminal's Ctrl-C reaches the whole process
    group): this process decides when they stop."""
    stats = RunStats()
    if not jobs:
        return stats
    stop = stop if stop is not None else threading.Event()
    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")
    pool = ProcessPoolExecutor(min(workers, len(jobs)), mp_context=context, initializer=_init_worker,
                               initargs=(tuple(sim_urls), image_size, max_steps, sim_options or {}))
    queue = iter(jobs)
    running: dict[Future, EpisodeJob] = {}
    bar = tqdm(total=len(jobs), desc="episodes", unit="ep", disable=not progress)
    try:
        while True:
            while len(running) < workers and not stop.is_set():
                job = next(queue, None)
                if job is None:
                    break
                with _signals_held():  # a worker started now is born with them blocked, then ignores them
                    running[pool.submit(_run_job, job)] = job
            if not running:
                break
            finished, _ = wait(running, timeout=0.5, return_when=FIRST_COMPLETED)
            for future in finished:
                job = running.pop(future)
                try:
                    outcome = future.result()
                except Exception as exc:  # a worker process died (BrokenProcessPool)
                    outcome = EpisodeOutcome(job, error=f"{type(exc).__name__}: {exc}")
                stats.add(outcome)
                elapsed = time.perf_counter() - started
                bar.set_postfix_str(f"{stats.steps_new / elapsed:.1f} steps/s, {len(stats.failures)} failed")
                bar.update(1)
    except BaseException:  # KeyboardInterrupt (a second Ctrl-C): cut the running episodes now
        for process in list((getattr(pool, "_processes", None) or {}).values()):  # (3.14: pool.kill_workers())
            process.kill()
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    finally:
        bar.close()
    pool.shutdown(wait=True)
    stats.wall_s = time.perf_counter() - started
    stats.episodes_unrun = len(jobs) - stats.episodes_new - len(stats.failures)
    stats.stopped = stats.episodes_unrun > 0
    return stats


@contextlib.contextmanager
def _signals_held() -> Iterator[None]:
    """SIGINT and SIGTERM blocked in this thread meanwhile (a process started now
    inherits the mask; a signal that comes is delivered when the block ends)."""
    held = {signal.SIGINT, signal.SIGTERM}
    before = signal.pthread_sigmask(signal.SIG_BLOCK, held)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, before)
