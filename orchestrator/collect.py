"""Expert data collection (DESIGN.md section 6; paper section 4.1 and Fig. 2).

Two stages:

1. **Rollouts.** The policy (the privileged expert by default) runs on every
   (task seed, init seed), one episode per job, in worker *processes* (spawn), each
   with its own simulator: an in-process :class:`Simulator` (MuJoCo and its EGL
   context are never shared across processes or threads) or an
   :class:`HttpSimClient` over ``--sim-url``. Per episode::

       OUT/frames/{task}_{init}/goal.png, 000.png (initial), 001.png ... (after each step)
       OUT/episodes/{task}_{init}.json   (written last, atomically: it marks the episode done)

   A rerun skips every episode whose JSON exists; a crash loses at most the
   episodes in flight (their frames are rewritten on the next run).

2. **Relabeling** (:func:`build_llava_dataset`, pure: files only, no MuJoCo). Every
   step t of every episode gives two LLaVA conversation examples, both labelled
   with the expert action a*_t:

   - propose: images (goal, frame t), the last ``HISTORY_LENGTH`` actions before t;
   - reflect: images (goal, frame t, frame min(t+H, T)), the plan a_t .. a_{t+H-1}
     actually executed (truncated at the episode end, T = number of steps).

   Frame t is the observation the policy saw before action t, so frame min(t+H, T)
   is the one after the plan's last action.
"""

from __future__ import annotations

import base64
import binascii
import json
import multiprocessing
import random
import shlex
import shutil
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from multiprocessing import util as mp_util
from pathlib import Path
from typing import Any, Protocol

from tqdm import tqdm

from services.common.actions import DONE, format_action, legal_actions, parse_action
from services.common.files import write_atomic
from services.common.images import PNG_SIGNATURE
from services.common.schemas import MAX_IMAGE_SIDE, MIN_IMAGE_SIDE, ExpertResponse, ImagePayload, TaskSpec
from services.vlm_server.prompts import HISTORY_LENGTH, propose_prompt, reflect_prompt

from .clients import SimClient

EPISODES_DIR = "episodes"
FRAMES_DIR = "frames"
LLAVA_FILE = "llava.json"
MANIFEST_FILE = "manifest.json"
GOAL_FRAME = "goal.png"
MAX_STEPS = 50
DEFAULT_HORIZON = 5
EPISODE_FORMAT_VERSION = 1
KINDS = ("propose", "reflect")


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


# -------------------------------------------------------------------------- policies


class Policy(Protocol):
    """Chooses the action to execute; the expert's decision is always at hand (it is the label)."""

    name: str

    def act(self, expert: ExpertResponse) -> str: ...


class ExpertPolicy:
    """Executes the oracle's action (behaviour-cloning data)."""

    name = "expert"

    def act(self, expert: ExpertResponse) -> str:
        return expert.action


class NoisyExpertPolicy:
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


class HastyExpertPolicy:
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


# name -> (noise, episode) -> the policy of that episode (seeded from it)
POLICIES: dict[str, Callable[[float, EpisodeKey], Policy]] = {
    "expert": lambda noise, key: ExpertPolicy(),
    "noisy-expert": lambda noise, key: NoisyExpertPolicy(noise, f"collect:{key.task_seed}:{key.init_seed}:{noise:g}"),
    "hasty-expert": lambda noise, key: HastyExpertPolicy(noise, f"collect:{key.task_seed}:{key.init_seed}:{noise:g}"),
}


# --------------------------------------------------------------------------- request


@dataclass(frozen=True)
class CollectRequest:
    """What ``reflectvlm collect`` was asked to do."""

    out_dir: Path
    tasks: str = "train"
    inits: int = 5
    limit: int = 0
    workers: int = 2
    horizon: int = DEFAULT_HORIZON
    image_size: int = 224
    max_steps: int = MAX_STEPS
    policy: str = "expert"
    sim_urls: tuple[str, ...] = ()
    noise: float = 0.25  # noisy-expert: probability of a random action per step; hasty-expert: of a rushed pick-up
    sim_options: dict[str, Any] = field(default_factory=dict, repr=False)  # HttpSimClient's timeout, retries, token

    def __post_init__(self) -> None:
        checks = [
            (self.inits >= 1, f"inits must be >= 1, got {self.inits}"),
            (self.limit >= 0, f"limit must be >= 0 (0: no limit), got {self.limit}"),
            (self.workers >= 1, f"workers must be >= 1, got {self.workers}"),
            (self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}"),
            (1 <= self.max_steps <= MAX_STEPS, f"max_steps must be 1..{MAX_STEPS}, got {self.max_steps}"),
            (MIN_IMAGE_SIDE <= self.image_size <= MAX_IMAGE_SIDE,
             f"image_size must be {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE}, got {self.image_size}"),
            (self.policy in POLICIES, f"unknown policy {self.policy!r}; registered: {', '.join(sorted(POLICIES))}"),
            (0.0 <= self.noise <= 1.0, f"noise must be in [0, 1], got {self.noise}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    def keys(self) -> list[EpisodeKey]:
        """Every (task, init) of the request, task-major (raises ValueError for an unknown task set)."""
        from services.sim_worker.assembly.tasksets import task_set

        seeds = task_set(self.tasks)
        if self.limit:
            seeds = seeds[: self.limit]
        return [EpisodeKey(seed, init) for seed in seeds for init in range(self.inits)]

    def command(self) -> str:
        """The canonical command line that makes this request."""
        parts = ["reflectvlm", "collect", "--tasks", self.tasks, "--inits", str(self.inits), "--workers",
                 str(self.workers), "--out", str(self.out_dir), "--horizon", str(self.horizon), "--image-size",
                 str(self.image_size), "--max-steps", str(self.max_steps), "--policy", self.policy]
        if self.policy != "expert":
            parts += ["--noise", repr(self.noise)]
        if self.limit:
            parts += ["--limit", str(self.limit)]
        for url in self.sim_urls:
            parts += ["--sim-url", url]
        return shlex.join(parts)


# --------------------------------------------------------------------------- episode


@dataclass
class EpisodeOutcome:
    """What a worker reports back for one episode (small and picklable)."""

    key: EpisodeKey
    steps: int = 0
    success: bool = False
    sim_s: float = 0.0
    expert_s: float = 0.0
    wall_s: float = 0.0
    error: str | None = None


def png_bytes(payload: ImagePayload) -> bytes:
    """The PNG bytes of a payload, as they came (no re-encode)."""
    try:
        data = base64.b64decode(payload.data, validate=True)
    except (binascii.Error, ValueError) as exc:
        raise ValueError(f"image payload is not valid base64: {exc}") from exc
    if not data.startswith(PNG_SIGNATURE):
        raise ValueError(f"image payload is not a PNG (format {payload.format!r}, first bytes {data[:8]!r})")
    return data


def collect_episode(sim: SimClient, policy: Policy, key: EpisodeKey, out_dir: Path, image_size: int = 224,
                    max_steps: int = MAX_STEPS) -> EpisodeOutcome:
    """Roll out one episode, write its frames, then its JSON record (last, atomically)."""
    started = time.perf_counter()
    frames = key.frames_path(out_dir)
    shutil.rmtree(frames, ignore_errors=True)  # leftovers of an interrupted run
    frames.mkdir(parents=True)
    task = TaskSpec(seed=key.task_seed)
    size = (image_size, image_size)
    sim_s = expert_s = 0.0

    tick = time.perf_counter()
    reset = sim.reset(task, key.init_seed, size)
    sim_s += time.perf_counter() - tick
    (frames / GOAL_FRAME).write_bytes(png_bytes(reset.goal_image))
    (frames / frame_name(0)).write_bytes(png_bytes(reset.image))

    state, success, steps = reset.state, False, []
    for t in range(max_steps):
        tick = time.perf_counter()
        expert = sim.expert(task, state)  # the label, for the state of frame t
        expert_s += time.perf_counter() - tick
        action = policy.act(expert)
        tick = time.perf_counter()
        result = sim.step(task, state, action, size)
        sim_s += time.perf_counter() - tick
        (frames / frame_name(t + 1)).write_bytes(png_bytes(result.image))
        steps.append({
            "t": t,
            "action": action,
            "expert_action": expert.action,
            "acceptable": list(expert.acceptable),
            "executed": result.executed,
            "reason": result.reason,
            "task_status": expert.task_status,
            "piece_status": dict(expert.piece_status),
            "piece_facts": {color: facts.model_dump() for color, facts in expert.piece_facts.items()},
        })
        state, success = result.state, result.success
        if success or action == DONE:
            break

    wall_s = time.perf_counter() - started
    record = {
        "version": EPISODE_FORMAT_VERSION,
        "name": key.name,
        "task": task.model_dump(),
        "init_seed": key.init_seed,
        "colors": list(reset.colors),
        "policy": policy.name,
        "image_size": list(size),
        "max_steps": max_steps,
        "frames_dir": f"{FRAMES_DIR}/{key.name}",
        "steps": steps,
        "success": success,
        "num_steps": len(steps),
        "timings": {"sim_s": round(sim_s, 4), "expert_s": round(expert_s, 4), "wall_s": round(wall_s, 4)},
    }
    key.json_path(out_dir).parent.mkdir(parents=True, exist_ok=True)
    write_atomic(key.json_path(out_dir), (json.dumps(record, indent=2) + "\n").encode())
    return EpisodeOutcome(key, len(steps), success, sim_s, expert_s, wall_s)


# ---------------------------------------------------------------- worker processes

_worker: dict[str, Any] = {}


def _init_worker(sim_urls: tuple[str, ...], image_size: int, policy: str, noise: float = 0.0,
                 sim_options: dict[str, Any] | None = None) -> None:
    """Runs once in each spawned worker: its own simulator, closed when the process exits."""
    if sim_urls:
        from .clients import HttpSimClient

        sim = HttpSimClient(list(sim_urls), **(sim_options or {}))
    else:
        from services.sim_worker.simulator import Simulator

        sim = Simulator(cache_size=4, default_image_size=(image_size, image_size))  # boards come once each
    mp_util.Finalize(None, sim.close, exitpriority=10)  # runs before the interpreter's thread shutdown
    _worker.update(sim=sim, policy=policy, noise=noise)


def _run_job(key: EpisodeKey, out_dir: Path, image_size: int, max_steps: int) -> EpisodeOutcome:
    started = time.perf_counter()
    try:
        policy = POLICIES[_worker["policy"]](_worker["noise"], key)
        return collect_episode(_worker["sim"], policy, key, out_dir, image_size, max_steps)
    except Exception as exc:  # one bad episode fails itself, not the batch; no JSON, so a rerun retries it
        return EpisodeOutcome(key, wall_s=time.perf_counter() - started, error=f"{type(exc).__name__}: {exc}")


@dataclass
class RunStats:
    """The rollouts of this invocation."""

    episodes_new: int = 0
    episodes_skipped: int = 0
    steps_new: int = 0
    successes_new: int = 0
    sim_s: float = 0.0
    expert_s: float = 0.0
    wall_s: float = 0.0
    failures: list[dict] = field(default_factory=list)

    def add(self, outcome: EpisodeOutcome) -> None:
        if outcome.error is not None:
            self.failures.append({"task": outcome.key.task_seed, "init_seed": outcome.key.init_seed,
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


def pending(keys: Iterable[EpisodeKey], out_dir: Path) -> list[EpisodeKey]:
    """The keys whose episode JSON does not exist yet (an episode with a JSON is complete)."""
    return [k for k in keys if not k.json_path(out_dir).exists()]


def run_rollouts(request: CollectRequest, todo: Sequence[EpisodeKey], progress: bool = True) -> RunStats:
    """Collect ``todo`` in ``request.workers`` spawned processes; a tqdm bar over episodes."""
    stats = RunStats()
    if not todo:
        return stats
    out_dir = Path(request.out_dir)
    started = time.perf_counter()
    context = multiprocessing.get_context("spawn")
    workers = min(request.workers, len(todo))
    with ProcessPoolExecutor(workers, mp_context=context, initializer=_init_worker,
                             initargs=(tuple(request.sim_urls), request.image_size, request.policy,
                                       request.noise, request.sim_options)) as pool:
        futures: dict[Future, EpisodeKey] = {
            pool.submit(_run_job, key, out_dir, request.image_size, request.max_steps): key for key in todo
        }
        with tqdm(total=len(futures), desc="episodes", unit="ep", disable=not progress) as bar:
            for future in as_completed(futures):
                try:
                    outcome = future.result()
                except Exception as exc:  # a worker process died (BrokenProcessPool)
                    outcome = EpisodeOutcome(futures[future], error=f"{type(exc).__name__}: {exc}")
                stats.add(outcome)
                elapsed = time.perf_counter() - started
                bar.set_postfix_str(f"{stats.steps_new / elapsed:.1f} steps/s, {len(stats.failures)} failed")
                bar.update(1)
    stats.wall_s = time.perf_counter() - started
    return stats


# ------------------------------------------------------------------------- dataset


class EpisodeFormatError(ValueError):
    """An episode JSON that cannot be relabeled; the message names the file and what was expected."""


_REQUIRED_EPISODE_KEYS = ("task", "init_seed", "colors", "steps")
_REQUIRED_STEP_KEYS = ("t", "action")


@dataclass(frozen=True)
class StoredEpisode:
    path: Path
    record: dict


def load_episodes(out_dir: Path) -> list[StoredEpisode]:
    """Every complete episode record under ``out_dir/episodes``, sorted by (task seed, init seed)."""
    episodes = []
    for path in (Path(out_dir) / EPISODES_DIR).glob("*.json"):
        try:
            episode = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise EpisodeFormatError(f"{path}: not valid JSON ({exc}); delete it to recollect the episode") from exc
        missing = [k for k in _REQUIRED_EPISODE_KEYS if k not in episode]
        if missing:
            raise EpisodeFormatError(f"{path}: missing {', '.join(missing)}; an episode record needs "
                                     f"{', '.join(_REQUIRED_EPISODE_KEYS)}")
        for index, step in enumerate(episode["steps"]):
            missing = [k for k in _REQUIRED_STEP_KEYS if k not in step]
            if missing or step["t"] != index:
                raise EpisodeFormatError(f"{path}: step {index} must have t={index} and an action, got {step}")
        episodes.append(StoredEpisode(path, episode))
    episodes.sort(key=lambda e: (int(e.record["task"]["seed"]), int(e.record["init_seed"])))
    return episodes


def _frames_dir(episode: dict) -> str:
    return episode.get("frames_dir") or f"{FRAMES_DIR}/{episode['task']['seed']}_{episode['init_seed']}"


def episode_examples(episode: dict, horizon: int) -> list[dict]:
    """The propose and reflect examples of one episode (paper Fig. 2), in step order."""
    frames = _frames_dir(episode)
    goal = f"{frames}/{GOAL_FRAME}"
    steps = episode["steps"]
    actions = [s["action"] for s in steps]  # what was executed: history and plans
    total = len(steps)
    seed, init = int(episode["task"]["seed"]), int(episode["init_seed"])
    examples = []
    for t, step in enumerate(steps):
        label = step.get("expert_action", step["action"])  # a*_t
        history = actions[max(0, t - HISTORY_LENGTH):t]
        plan = actions[t:t + horizon]
        future = min(t + horizon, total)
        common = {"task": seed, "init_seed": init, "t": t, "acceptable": list(step.get("acceptable", [label]))}
        for kind, images, prompt in (
            ("propose", [goal, f"{frames}/{frame_name(t)}"], propose_prompt(history, episode["colors"])),
            ("reflect", [goal, f"{frames}/{frame_name(t)}", f"{frames}/{frame_name(future)}"],
             reflect_prompt(history, plan, episode["colors"])),
        ):
            examples.append({
                "id": f"{seed}_{init}_t{t:03d}_{kind}",
                "image": images,
                "conversations": [{"from": "human", "value": prompt}, {"from": "gpt", "value": label}],
                "kind": kind,
                **common,
            })
    return examples


def _check_frames(out_dir: Path, stored: StoredEpisode, examples: list[dict]) -> None:
    episode = stored.record
    for path in sorted({p for ex in examples for p in ex["image"]}):
        if not (out_dir / path).is_file():
            total = len(episode["steps"])
            raise FileNotFoundError(
                f"{stored.path}: frame {out_dir / path} is missing; expected {total + 2} frames "
                f"({GOAL_FRAME}, {frame_name(0)}..{frame_name(total)}) in {out_dir / _frames_dir(episode)}; "
                "delete the episode JSON to recollect it")


def build_llava_dataset(out_dir: Path, horizon: int = DEFAULT_HORIZON) -> list[dict]:
    """LLaVA conversation examples from every episode JSON in ``out_dir``: deterministic
    (episodes sorted by task and init seed, steps in order, propose before reflect).
    Image paths are relative to ``out_dir``; every one is checked to exist."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    out_dir = Path(out_dir)
    examples = []
    for stored in load_episodes(out_dir):
        mine = episode_examples(stored.record, horizon)
        _check_frames(out_dir, stored, mine)
        examples.extend(mine)
    return examples


# ---------------------------------------------------------------------- top level


def _manifest(request: CollectRequest, requested: int, stats: RunStats, episodes: list[dict],
              examples: list[dict]) -> dict:
    by_kind = {kind: sum(1 for ex in examples if ex["kind"] == kind) for kind in KINDS}
    return {
        "episodes": len(episodes),
        "episodes_successful": sum(1 for e in episodes if e.get("success")),
        "steps": sum(len(e["steps"]) for e in episodes),
        "examples": {**by_kind, "total": len(examples)},
        "tasks": len({int(e["task"]["seed"]) for e in episodes}),
        "inits": request.inits,
        "horizon": request.horizon,
        "image_size": request.image_size,
        "policy": request.policy,
        "task_set": request.tasks,
        "episodes_requested": requested,
        "episodes_new": stats.episodes_new,
        "episodes_skipped": stats.episodes_skipped,
        "episodes_failed": len(stats.failures),
        "run": {
            "episodes_new": stats.episodes_new,
            "steps_new": stats.steps_new,
            "successes_new": stats.successes_new,
            "wall_s": round(stats.wall_s, 3),
            "steps_per_s": round(stats.steps_per_s, 3),
            "sim_s": round(stats.sim_s, 3),
            "expert_s": round(stats.expert_s, 3),
            "workers": request.workers,
            "simulator": list(request.sim_urls) or "in-process",
            "failures": stats.failures,
        },
        "llava": LLAVA_FILE,
        "command": request.command(),
    }


def collect(request: CollectRequest, progress: bool = True) -> dict:
    """Roll out what is missing, rebuild ``llava.json`` from all episodes in the output
    directory, write ``manifest.json``; returns the manifest."""
    out_dir = Path(request.out_dir)
    keys = request.keys()
    todo = pending(keys, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = run_rollouts(request, todo, progress=progress)
    stats.episodes_skipped = len(keys) - len(todo)
    episodes = [stored.record for stored in load_episodes(out_dir)]
    examples = build_llava_dataset(out_dir, request.horizon)
    write_atomic(out_dir / LLAVA_FILE, (json.dumps(examples, indent=1) + "\n").encode())
    manifest = _manifest(request, len(keys), stats, episodes, examples)
    write_atomic(out_dir / MANIFEST_FILE, (json.dumps(manifest, indent=2) + "\n").encode())
    return manifest


__all__ = [
    "CollectRequest",
    "EpisodeFormatError",
    "EpisodeKey",
    "EpisodeOutcome",
    "ExpertPolicy",
    "NoisyExpertPolicy",
    "POLICIES",
    "RunStats",
    "StoredEpisode",
    "build_llava_dataset",
    "collect",
    "collect_episode",
    "episode_examples",
    "load_episodes",
]
