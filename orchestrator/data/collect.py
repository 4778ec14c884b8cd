"""Expert data collection (DESIGN.md section 6; paper section 4.1 and Fig. 2), in two
stages:

1. **Rollouts** (:mod:`orchestrator.data.episodes`): the policy (the privileged expert
   by default, or a noisy or hasty one) runs on every (task seed, init seed), one
   episode per job, in worker processes, each with its own simulator (in process, or
   a client of ``--sim-url``). A rerun skips every episode whose JSON exists; a crash
   loses at most the episodes in flight.
2. **Relabelling** (:mod:`orchestrator.data.relabel`): ``llava.json`` from every
   episode in the output directory, then ``manifest.json``.
"""

from __future__ import annotations

import shlex
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..episode import MAX_STEPS
from ..planners.vlm import DEFAULT_HORIZON
from .episodes import POLICIES, EpisodeJob, EpisodeKey, RunStats, check_run, pending, run_in_workers
from .files import write_json
from .relabel import KINDS, LLAVA_FILE, build_llava_dataset, load_episodes

MANIFEST_FILE = "manifest.json"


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
        check_run(self.inits, self.limit, self.workers, self.max_steps, self.image_size, [
            (self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}"),
            (self.policy in POLICIES, f"unknown policy {self.policy!r}; registered: {', '.join(sorted(POLICIES))}"),
            (0.0 <= self.noise <= 1.0, f"noise must be in [0, 1], got {self.noise}"),
        ])

    def keys(self) -> list[EpisodeKey]:
        """Every (task, init) of the request, task-major (raises ValueError for an unknown task set)."""
        from services.sim_worker.assembly.tasksets import task_set

        seeds = task_set(self.tasks, self.limit)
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
        "episodes_unrun": stats.episodes_unrun,
        "stopped": stats.stopped,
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


def collect(request: CollectRequest, progress: bool = True, stop: threading.Event | None = None) -> dict:
    """Roll out what is missing, rebuild ``llava.json`` from all episodes in the output
    directory, write ``manifest.json``; returns the manifest. Once ``stop`` is set no
    episode starts and the running ones finish; the dataset and the manifest then
    cover the finished episodes (``stopped``, ``episodes_unrun``) and a rerun runs the
    rest (:func:`~orchestrator.data.episodes.run_in_workers`)."""
    out_dir = Path(request.out_dir)
    keys = request.keys()
    todo = pending(keys, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = [EpisodeJob(key, out_dir, request.policy, request.noise,
                       f"collect:{key.task_seed}:{key.init_seed}:{request.noise:g}") for key in todo]
    stats = run_in_workers(jobs, request.workers, request.image_size, request.max_steps, request.sim_urls,
                           request.sim_options, progress=progress, stop=stop)
    stats.episodes_skipped = len(keys) - len(todo)
    episodes = [stored.record for stored in load_episodes(out_dir)]
    examples = build_llava_dataset(out_dir, request.horizon)
    write_json(out_dir / LLAVA_FILE, examples, indent=1)
    manifest = _manifest(request, len(keys), stats, episodes, examples)
    write_json(out_dir / MANIFEST_FILE, manifest)
    return manifest
