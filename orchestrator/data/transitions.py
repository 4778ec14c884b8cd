"""Transition data for the diffusion dynamics model (paper appendix "Diffusion
Dynamics Model"): sub-optimal policies roll out on many boards, and every step gives
one (I_t, a_t, I_{t+1}) triple.

The sub-optimal policy with parameter p executes the expert's action, replaced with
probability p by an action drawn uniformly from the board's legal actions (the
paper's p = 0.2, 0.5, 0.7, 0.9, 1.0). ``done`` is never drawn (it would end the
episode at once and shows no change); the expert's own ``done`` ends an episode as in
expert collection. The draw is seeded per (task, init seed, p).

Episodes are collected exactly as ``reflectvlm collect`` does (its worker processes,
one in-process :class:`Simulator` each, its episode writer), one sub-directory per
p::

    OUT/p0.5/frames/{task}_{init}/000.png ...   OUT/p0.5/episodes/{task}_{init}.json

A rerun skips every episode whose JSON exists. At the end the index
``OUT/transitions.jsonl`` (see ``services/dynamics_server/data.py``) is rebuilt from
all episodes, and ``OUT/manifest.json`` written.
"""

from __future__ import annotations

import json
import shlex
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from services.common.files import write_atomic
from services.dynamics_server.data import HELD_OUT_FROM, INDEX_FILE, Transition, split_name

from ..episode import MAX_STEPS
from .episodes import EpisodeJob, EpisodeKey, check_run, frame_name, run_in_workers
from .files import write_json
from .relabel import load_episodes

MANIFEST_FILE = "manifest.json"
DEFAULT_P = (0.2, 0.5, 0.7, 0.9, 1.0)


def p_dir(p: float) -> str:
    """Sub-directory of the episodes collected with replacement probability ``p`` (``p0.5``)."""
    return f"p{p:g}"


def parse_p(text: str) -> tuple[float, ...]:
    """``"0.2,0.5,1"`` -> (0.2, 0.5, 1.0); each in [0, 1], no repeats."""
    try:
        values = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise ValueError(f"--p expects comma-separated probabilities like 0.2,0.5,1.0, got {text!r}") from exc
    if not values or any(not 0 <= v <= 1 for v in values):
        raise ValueError(f"--p expects probabilities in [0, 1], got {text!r}")
    if len({p_dir(v) for v in values}) != len(values):
        raise ValueError(f"--p lists a probability twice: {text!r}")
    return values


def policy_seed(key: EpisodeKey, p: float) -> str:
    return f"transitions:{key.task_seed}:{key.init_seed}:{p:g}"


# --------------------------------------------------------------------------- request


@dataclass(frozen=True)
class TransitionRequest:
    """What ``reflectvlm collect-transitions`` was asked to do."""

    out_dir: Path
    tasks: str = "seeds:0-99"
    inits: int = 1
    p: tuple[float, ...] = DEFAULT_P
    workers: int = 2
    image_size: int = 224
    max_steps: int = MAX_STEPS
    limit: int = 0
    held_out_from: int = HELD_OUT_FROM
    sim_urls: tuple[str, ...] = ()
    sim_options: dict[str, Any] = field(default_factory=dict, repr=False)  # HttpSimClient's timeout, retries, token

    def __post_init__(self) -> None:
        check_run(self.inits, self.limit, self.workers, self.max_steps, self.image_size, [
            (bool(self.p) and all(0 <= v <= 1 for v in self.p), f"p must be probabilities in [0, 1], got {self.p}"),
        ])

    def jobs(self) -> list[tuple[EpisodeKey, float]]:
        """Every (task, init, p) of the request, task-major (ValueError for an unknown task set)."""
        from services.sim_worker.assembly.tasksets import task_set

        seeds = task_set(self.tasks, self.limit)
        return [(EpisodeKey(seed, init), p) for seed in seeds for init in range(self.inits) for p in self.p]

    def command(self) -> str:
        parts = ["reflectvlm", "collect-transitions", "--tasks", self.tasks, "--inits", str(self.inits), "--p",
                 ",".join(f"{v:g}" for v in self.p), "--workers", str(self.workers), "--out", str(self.out_dir),
                 "--image-size", str(self.image_size), "--max-steps", str(self.max_steps)]
        if self.limit:
            parts += ["--limit", str(self.limit)]
        for url in self.sim_urls:
            parts += ["--sim-url", url]
        return shlex.join(parts)


# --------------------------------------------------------------------------- workers


def episode_jobs(jobs: list[tuple[EpisodeKey, float]], out_dir: Path) -> list[EpisodeJob]:
    """The episodes of ``jobs`` not yet complete, each a noisy expert into ``OUT/p<p>``."""
    return [EpisodeJob(key, out_dir / p_dir(p), "noisy-expert", p, policy_seed(key, p), (("p", p),))
            for key, p in jobs if not key.json_path(out_dir / p_dir(p)).exists()]


# --------------------------------------------------------------------------- index


def episode_transitions(record: dict, sub: str, held_out_from: int = HELD_OUT_FROM) -> list[Transition]:
    """The transitions of one stored episode (frame t, action t, frame t + 1)."""
    task, init = int(record["task"]["seed"]), int(record["init_seed"])
    frames = f"{sub}/{record.get('frames_dir') or f'frames/{task}_{init}'}"
    p = float(sub[1:]) if sub.startswith("p") else float("nan")
    out = []
    for step in record["steps"]:
        t = int(step["t"])
        expert = step.get("expert_action")
        out.append(Transition(
            task=task, init=init, p=p, t=t, action=step["action"], executed=bool(step.get("executed", True)),
            image=f"{frames}/{frame_name(t)}", next_image=f"{frames}/{frame_name(t + 1)}",
            episode=f"{sub}/{task}_{init}", expert_action=expert, random=expert is not None and
            step["action"] != expert, split=split_name(task, held_out_from),
        ))
    return out


def build_index(out_dir: Path, held_out_from: int = HELD_OUT_FROM) -> list[Transition]:
    """Every transition of every episode under ``out_dir/p*/``, sorted by (p, task,
    init, t); every frame is checked to exist."""
    out_dir = Path(out_dir)
    transitions = []
    for sub in sorted((d for d in out_dir.glob("p*") if d.is_dir()), key=lambda d: float(d.name[1:])):
        for stored in load_episodes(sub):
            mine = episode_transitions(stored.record, sub.name, held_out_from)
            for tr in mine:
                for path in (tr.image, tr.next_image):
                    if not (out_dir / path).is_file():
                        raise FileNotFoundError(f"{stored.path}: frame {out_dir / path} is missing; delete the "
                                                "episode JSON to recollect it")
            transitions.extend(mine)
    return transitions


def write_index(out_dir: Path, transitions: list[Transition]) -> Path:
    lines = "".join(json.dumps(tr.to_json()) + "\n" for tr in transitions)
    path = Path(out_dir) / INDEX_FILE
    write_atomic(path, lines.encode())
    return path


def collect_transitions(request: TransitionRequest, progress: bool = True, stop: threading.Event | None = None
                        ) -> dict:
    """Roll out what is missing, rebuild the index from all episodes, write the manifest;
    returns it. Once ``stop`` is set no episode starts and the running ones finish; the
    index and the manifest then cover the finished episodes (``stopped``,
    ``episodes_unrun``) and a rerun runs the rest."""
    out_dir = Path(request.out_dir)
    jobs = request.jobs()
    todo = episode_jobs(jobs, out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    stats = run_in_workers(todo, request.workers, request.image_size, request.max_steps, request.sim_urls,
                           request.sim_options, progress=progress, stop=stop)
    transitions = build_index(out_dir, request.held_out_from)
    write_index(out_dir, transitions)
    by_split = {s: sum(1 for t in transitions if t.split == s) for s in ("train", "held_out")}
    manifest = {
        "transitions": len(transitions),
        "by_split": by_split,
        "by_p": {f"{p:g}": sum(1 for t in transitions if t.p == p) for p in sorted({t.p for t in transitions})},
        "executed": sum(1 for t in transitions if t.executed),
        "random_actions": sum(1 for t in transitions if t.random),
        "episodes": len({(t.episode) for t in transitions}),
        "boards": len({t.task for t in transitions}),
        "held_out_from": request.held_out_from,
        "episodes_requested": len(jobs),
        "episodes_new": stats.episodes_new,
        "episodes_skipped": len(jobs) - len(todo),
        "episodes_failed": len(stats.failures),
        "episodes_unrun": stats.episodes_unrun,
        "stopped": stats.stopped,
        "run": {"steps_new": stats.steps_new, "wall_s": round(stats.wall_s, 3),
                "steps_per_s": round(stats.steps_per_s, 3), "workers": request.workers,
                "simulator": list(request.sim_urls) or "in-process", "failures": stats.failures},
        "index": INDEX_FILE,
        "image_size": request.image_size,
        "command": request.command(),
    }
    write_json(out_dir / MANIFEST_FILE, manifest)
    return manifest


__all__ = [
    "DEFAULT_P",
    "TransitionRequest",
    "build_index",
    "collect_transitions",
    "episode_transitions",
    "p_dir",
    "parse_p",
    "write_index",
]
