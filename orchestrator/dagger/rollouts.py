"""DAgger rollouts (paper section 4.1, Algorithm 1; Fig. 2 relabelling), written
idempotently: what one rollout job does, and how an iteration's samples are read back.

**The episode** (:func:`dagger_episode`). At every step the expert's action a*_t (and
its acceptable set) labels the state; the learner (the VLM's proposal on the goal and
current images) is asked too, and a seeded coin decides which is executed: the
learner's with probability ``p``, else the expert's. The record has the format of
:mod:`orchestrator.data.collect` (``action`` is what was executed, ``expert_action`` the
label), plus who executed each step and what the learner proposed, so
:func:`orchestrator.data.collect.build_llava_dataset` relabels it: for every step a propose
example ((I_g, I_t), a*_t) and a reflect example ((I_g, I_t, I_{t+H}, a_{t:t+H-1}),
a*_t), the plan and the future frame taken from the executed trajectory.

**One job, one directory** (:func:`execute_rollout`). A job writes everything into a
staging directory ``OUT/.staging-<name>-<random>/`` (frames, the episode JSON, the
job's ``llava.json`` of samples, and ``job.json`` last), then renames it to
``OUT/<name>`` (``t<task>_s<init>``) in one ``rename``: a reader sees the whole
directory or none of it. A job delivered twice leaves one copy: a delivery that
finds the directory complete returns at once; two running at the same time both
finish, the first rename wins and the second discards its copy. A worker killed
mid-job leaves only a staging directory, which nothing reads (and the loop deletes).

**Reading back** (:func:`complete_jobs`, :func:`aggregate`): only complete job
directories (no leading dot, ``job.json`` present) are read.
"""

from __future__ import annotations

import errno
import json
import os
import random
import shutil
import time
import uuid
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from services.common.actions import parse_action
from services.common.schemas import PolicyResponse, ProposeRequest
from services.vlm_server.prompts import HISTORY_LENGTH

from ..clients import PolicyClient, SimClient
from ..data.episodes import EPISODES_DIR, Choice, EpisodeKey, StepView, run_labelled_episode
from ..data.files import write_json
from ..data.relabel import KINDS, LLAVA_FILE, build_llava_dataset
from .jobs import RolloutJob

JOB_FILE = "job.json"
STAGING_PREFIX = ".staging-"
LEARNER, EXPERT = "learner", "expert"


class PolicyVersionMismatch(RuntimeError):
    """The VLM answered with another model version than the job's (a server not yet
    reloaded, or a fleet mid-reload): the attempt fails and the job is retried."""


# ---------------------------------------------------------------------- the episode


def learner_action(policy: PolicyClient, request: ProposeRequest, job: RolloutJob) -> PolicyResponse:
    answer = policy.propose(request)
    if job.model_version and answer.model_version != job.model_version:
        raise PolicyVersionMismatch(
            f"the VLM answered as {answer.model_version!r}, the job wants {job.model_version!r} (checkpoint "
            f"{job.checkpoint}); reload the vlm_server with that checkpoint (POST /admin/reload), or run "
            "`reflectvlm dagger` with --vlm-url so it does")
    return answer


class LearnerMix:
    """DAgger's chooser (paper Algorithm 1): at each state the learner proposes, and its
    action is executed with probability ``p``, the expert's otherwise (seeded by the job);
    every state is labelled by the expert."""

    def __init__(self, policy: PolicyClient | None, job: RolloutJob):
        if policy is None and job.p > 0:
            raise ValueError(f"p = {job.p} needs a policy (the learner), got none")
        self.policy, self.job = policy, job
        self.name = f"dagger(p={job.p})"
        self._rng = random.Random(job.rng_seed)
        self._versions: set[str] = set()
        self._vlm_s = 0.0

    def choose(self, expert, view: StepView) -> Choice:
        proposal = None
        if self.job.p > 0:
            request = ProposeRequest(goal_image=view.goal_image, image=view.image,
                                     history=view.history[-HISTORY_LENGTH:], colors=view.colors)
            tick = time.perf_counter()
            try:
                answer = learner_action(self.policy, request, self.job)
            finally:
                self._vlm_s += time.perf_counter() - tick
            proposal = answer.action
            self._versions.add(answer.model_version)
        by = LEARNER if proposal is not None and self._rng.random() < self.job.p else EXPERT
        return Choice(proposal if by == LEARNER else expert.action, {"learner_action": proposal, "executed_by": by})

    def summary(self, steps: list[dict]) -> dict:
        agree = [s["learner_action"] in s["acceptable"] for s in steps if s["learner_action"] is not None]
        versions = self._versions
        return {
            "learner_steps": sum(s["executed_by"] == LEARNER for s in steps),
            "learner_accuracy": (sum(agree) / len(agree)) if agree else None,
            "model_versions": {} if not versions else {"vlm": min(versions) if len(versions) == 1
                                                       else sorted(versions)},
        }

    def timings(self) -> dict[str, float]:
        return {"vlm_s": self._vlm_s}


def dagger_episode(sim: SimClient, policy: PolicyClient | None, job: RolloutJob, out_dir: Path,
                   step_delay_s: float = 0.0) -> dict:
    """Roll out one episode of ``job`` into ``out_dir`` (frames, then the episode
    JSON); returns the record. ``policy`` may be ``None`` only when ``p == 0``."""
    return run_labelled_episode(sim, LearnerMix(policy, job), EpisodeKey(job.task_seed, job.init_seed), out_dir,
                                job.image_size, job.max_steps, step_delay_s, extra={"checkpoint": job.checkpoint})


# -------------------------------------------------------------------- one job's dir


@dataclass(frozen=True)
class RolloutOutcome:
    """What a delivery of a job did: ``published`` (its copy is the one kept) or
    ``duplicate`` (the job was already complete; nothing was kept from this delivery)."""

    job_id: str
    status: str
    path: str
    steps: int = 0
    success: bool = False
    samples: int = 0
    learner_steps: int = 0
    wall_s: float = 0.0

    def to_json(self) -> dict:
        return dict(self.__dict__)


def job_path(job: RolloutJob) -> Path:
    return Path(job.out_dir) / job.dir_name


def is_complete(path: Path) -> bool:
    return (path / JOB_FILE).is_file()


def _outcome_of(job: RolloutJob, path: Path, status: str, wall_s: float = 0.0) -> RolloutOutcome:
    info = json.loads((path / JOB_FILE).read_text())["outcome"]
    return RolloutOutcome(job.job_id, status, str(path), info["steps"], info["success"], info["samples"],
                          info["learner_steps"], round(wall_s, 3))


def publish(staging: Path, final: Path) -> bool:
    """Rename the complete ``staging`` directory to ``final``; ``False`` (and
    ``staging`` removed) when ``final`` already exists: another delivery won."""
    try:
        os.rename(staging, final)
    except OSError as exc:
        if exc.errno in (errno.EEXIST, errno.ENOTEMPTY) or final.exists():
            shutil.rmtree(staging, ignore_errors=True)
            return False
        raise
    _fsync_dir(final.parent)
    return True


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def execute_rollout(job: RolloutJob, sim: SimClient, policy: PolicyClient | None, step_delay_s: float = 0.0,
                    before_publish: Callable[[Path], None] | None = None) -> RolloutOutcome:
    """Run ``job`` unless its directory is complete, and publish its directory
    (see the module docstring). ``before_publish(staging)`` is a test hook."""
    started = time.perf_counter()
    final = job_path(job)
    if is_complete(final):
        return _outcome_of(job, final, "duplicate")
    final.parent.mkdir(parents=True, exist_ok=True)
    staging = final.parent / f"{STAGING_PREFIX}{job.dir_name}-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    staging.mkdir()
    try:
        record = dagger_episode(sim, policy, job, staging, step_delay_s)
        examples = build_llava_dataset(staging, job.horizon)  # paper Fig. 2, from the executed trajectory
        write_json(staging / LLAVA_FILE, examples, indent=1)
        outcome = {"steps": record["num_steps"], "success": record["success"], "samples": len(examples),
                   "learner_steps": record["learner_steps"], "model_versions": record["model_versions"],
                   "wall_s": round(time.perf_counter() - started, 3), "pid": os.getpid()}
        write_json(staging / JOB_FILE, {"job_id": job.job_id, "job": job.to_json(), "outcome": outcome}, indent=1)
        if before_publish is not None:
            before_publish(staging)
        won = publish(staging, final)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return _outcome_of(job, final, "published" if won else "duplicate", time.perf_counter() - started)


def remove_staging(out_dir: Path) -> list[str]:
    """Delete what killed deliveries left behind (call when no worker writes here)."""
    removed = []
    for path in Path(out_dir).glob(f"{STAGING_PREFIX}*"):
        shutil.rmtree(path, ignore_errors=True)
        removed.append(path.name)
    return removed


# ---------------------------------------------------------------------- reading back


def complete_jobs(out_dir: Path, names: Iterable[str] | None = None) -> dict[str, Path]:
    """Complete job directories under ``out_dir`` by name (only ``names`` when given)."""
    out_dir = Path(out_dir)
    if names is not None:
        return {n: out_dir / n for n in names if is_complete(out_dir / n)}
    if not out_dir.is_dir():
        return {}
    return {p.name: p for p in sorted(out_dir.iterdir())
            if not p.name.startswith(".") and p.is_dir() and is_complete(p)}


def aggregate(out_dir: Path, names: Sequence[str], dataset_dir: Path, kinds: Sequence[str] = KINDS,
              id_prefix: str = "") -> dict:
    """The samples of the complete jobs ``names`` under ``out_dir`` as one LLaVA
    dataset in ``dataset_dir/llava.json`` (image paths relative to it; only examples
    of ``kinds``); returns its manifest (also written as ``manifest.json``)."""
    unknown = sorted(set(kinds) - set(KINDS))
    if unknown:
        raise ValueError(f"unknown example kind(s) {unknown}; kinds are {', '.join(KINDS)}")
    dataset_dir = Path(dataset_dir)
    dataset_dir.mkdir(parents=True, exist_ok=True)
    jobs = complete_jobs(out_dir, names)
    examples, episodes = [], []
    for name in sorted(jobs):
        path = jobs[name]
        for example in json.loads((path / LLAVA_FILE).read_text()):
            if example["kind"] not in kinds:
                continue
            example = dict(example, id=f"{id_prefix}{example['id']}",
                           image=[os.path.relpath(path / p, dataset_dir) for p in example["image"]])
            examples.append(example)
        for episode in (path / EPISODES_DIR).glob("*.json"):
            episodes.append(json.loads(episode.read_text()))
    steps = sum(e["num_steps"] for e in episodes)
    learner = sum(e.get("learner_steps", 0) for e in episodes)
    manifest = {
        "jobs": len(jobs),
        "jobs_missing": sorted(set(names) - set(jobs)),
        "episodes": len(episodes),
        "episodes_successful": sum(1 for e in episodes if e["success"]),
        "steps": steps,
        "learner_steps": learner,
        "learner_fraction": round(learner / steps, 4) if steps else 0.0,
        "examples": {**{k: sum(1 for e in examples if e["kind"] == k) for k in KINDS}, "total": len(examples)},
        "learner": learner_agreement(episodes),
        "kinds": list(kinds),
        "llava": LLAVA_FILE,
    }
    write_json(dataset_dir / LLAVA_FILE, examples, indent=1)
    write_json(dataset_dir / "manifest.json", manifest, indent=1)
    return manifest


def learner_agreement(episodes: Iterable[dict]) -> dict:
    """How the learner did on the states its rollouts reached (with p 1, the closed
    loop's own states): the share of its proposals in the expert's acceptable set, by
    the expert's verb, and how many episodes ran to their step limit (the loops the
    closed loop dies in; their states are what the next round learns from)."""
    asked, agreed, by_verb = 0, 0, {}
    episodes = list(episodes)
    for episode in episodes:
        for step in episode["steps"]:
            if step.get("learner_action") is None:
                continue
            verb = parse_action(step["expert_action"]).verb
            right = step["learner_action"] in step["acceptable"]
            asked, agreed = asked + 1, agreed + right
            counts = by_verb.setdefault(verb, [0, 0])
            counts[0], counts[1] = counts[0] + 1, counts[1] + right
    return {
        "steps": asked,
        "accuracy": round(agreed / asked, 4) if asked else None,
        "by_expert_verb": {verb: {"steps": n, "accuracy": round(right / n, 4)}
                           for verb, (n, right) in sorted(by_verb.items())},
        "episodes_at_step_limit": sum(1 for e in episodes if not e["success"] and e["num_steps"] >= e["max_steps"]),
    }


def filter_dataset(source: Path, dataset_dir: Path, kinds: Sequence[str]) -> dict:
    """A copy of the LLaVA dataset at ``source`` (a directory with ``llava.json``, or
    the file) with only the examples of ``kinds``, image paths made absolute."""
    file = source / LLAVA_FILE if source.is_dir() else source
    if not file.is_file():
        raise FileNotFoundError(f"expected a LLaVA dataset at {file} (run `reflectvlm collect` first)")
    root = file.parent.resolve()
    kept = [dict(e, image=[str(root / p) for p in e["image"]]) for e in json.loads(file.read_text())
            if e.get("kind", "propose") in kinds]
    dataset_dir.mkdir(parents=True, exist_ok=True)
    write_json(dataset_dir / LLAVA_FILE, kept, indent=1)
    manifest = {"source": str(file), "kinds": list(kinds), "examples": len(kept)}
    write_json(dataset_dir / "manifest.json", manifest, indent=1)
    return manifest


__all__ = [
    "EXPERT",
    "JOB_FILE",
    "LEARNER",
    "PolicyVersionMismatch",
    "RolloutOutcome",
    "aggregate",
    "complete_jobs",
    "dagger_episode",
    "execute_rollout",
    "filter_dataset",
    "is_complete",
    "job_path",
    "publish",
    "remove_staging",
]
