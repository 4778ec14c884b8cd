"""DAgger post-training with reflection (paper section 4.1, Algorithm 1; Table 1).

``reflectvlm dagger --iterations K --trajectories N --out runs/dagger/NAME`` runs K
iterations; each has six phases, recorded in ``NAME/state.json`` as they finish, so
a crash at any point resumes where it stopped when the same command runs again:

1. ``enqueue``: N rollout jobs (distinct training boards with seeds below
   ``held_out_from``, a seeded init seed each) go to the Redis queue
   (:mod:`orchestrator.jobs`), each with the iteration's policy (``--init`` for the
   first, the previous iteration's checkpoint after), p and H. Idempotent: a job
   already queued, running or done is not enqueued again.
2. ``rollouts``: ``--workers W`` local worker processes are started (0: external
   ``reflectvlm worker`` processes do the work) and the loop waits, with a progress
   bar, until every job is complete on disk or has failed for good (its error kept).
   Abandoned jobs are handed out again, retries that are due go back to the queue,
   and a job that vanished from Redis (a restarted Redis) is enqueued again.
3. ``aggregate``: the iteration's complete job directories become one LLaVA dataset
   (``iter_k/dataset``); the training set of the iteration is the expert data
   (``--data``) plus the datasets of iterations 1..k (Algorithm 1's D).
   ``--no-reflect-data`` keeps only the propose examples, of the expert data too.
4. ``train``: :func:`services.vlm_server.train.train` fine-tunes the iteration's
   policy (LoRA with ``--lora``, else all weights) on that set into
   ``iter_k/checkpoint`` (a rerun continues from its resume point).
5. ``reload``: with ``--vlm-url``, the VLM server is told to serve the new
   checkpoint (``POST /admin/reload``), which the next iteration's workers then ask.
6. ``evaluate``: :func:`orchestrator.evaluate.evaluate` on the first ``--eval-tasks``
   tasks of eval100, modes ``propose`` and ``reflect-sim`` (testing without and with
   reflection), into ``iter_k/eval``.

Each iteration writes ``iter_k/summary.json`` with its variant rows (paper Table 1:
``w/o reflect`` = trained without reflect data, tested with propose; ``w/o
reflect@test`` = trained with, tested with propose; ``reflect w/ sim`` = trained with,
tested with reflect-sim); the run writes ``summary.json`` and ``table.md``.
:func:`variant_table` puts several runs (one with and one without ``--no-reflect-data``)
into one table (``reflectvlm dagger-table``). :func:`add_evaluation` (``reflectvlm
dagger-eval``) evaluates finished iterations again (more modes, tasks or seeds;
iteration 0 is ``--init``) and rewrites the summaries and the table. :func:`export_run`
(``reflectvlm dagger-export``) copies the checkpoints and evaluations of a run, small
enough to keep in git, into a directory that ``dagger-eval`` and ``dagger-table`` take.

Run directory::

    NAME/state.json  summary.json  table.md  logs/worker-*.log
    NAME/expert_data/<i>/llava.json        (--no-reflect-data: propose-only copies of --data)
    NAME/iter_k/rollouts/t<task>_s<init>/  (one complete directory per job, see orchestrator.rollouts)
    NAME/iter_k/dataset/llava.json         (the iteration's samples)
    NAME/iter_k/checkpoint/                (save_pretrained + training_record.json)
    NAME/iter_k/eval/                      (results.jsonl, summary.json, results.md)
    NAME/iter_k/summary.json
    NAME/iter_0/eval/  NAME/iter_0/summary.json   (dagger-eval --iteration 0: the --init policy)
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import random
import re
import shlex
import socket
import sys
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from pydantic import Field

from services.common.files import write_atomic
from services.common.schemas import RequestModel
from services.common.settings import WorkerSettings
from services.sim_worker.assembly.tasksets import is_held_out

from .collect import KINDS, LLAVA_FILE
from .jobs import MISSING, TERMINAL_FAILURES, JobQueue, QueueUnavailable, RolloutJob

logger = logging.getLogger("reflectvlm.dagger")

PHASES = ("enqueue", "rollouts", "aggregate", "train", "reload", "evaluate")
STATE_FILE = "state.json"
STATE_LOCK_FILE = ".state.lock"
SUMMARY_FILE = "summary.json"
TABLE_FILE = "table.md"
EVAL_LOG = "dagger-eval.log"  # the log of an evaluation the API started
STATE_VERSION = 1
DEFAULT_EVAL_MODES = ("propose", "reflect-sim")

# paper Table 1: (name, trained with reflect data, test mode)
VARIANTS = (
    ("w/o reflect", False, "propose"),
    ("w/o reflect@test", True, "propose"),
    ("reflect w/ diffusion", True, "reflect-diffusion"),
    ("reflect w/ sim", True, "reflect-sim"),
)


class DaggerError(RuntimeError):
    """The loop cannot go on (the message says why and what to do)."""


class DaggerInterrupted(RuntimeError):
    """Raised by a test hook between phases (simulates a crash)."""


# ---------------------------------------------------------------------- the request


def _absolute(path: str) -> str:
    return str(Path(path).expanduser().resolve())


@dataclass(frozen=True)
class DaggerConfig:
    """What ``reflectvlm dagger`` was asked to do. Paths are made absolute."""

    out_dir: str
    iterations: int = 1
    trajectories: int = 100
    workers: int = 1
    p: float = 0.5
    horizon: int = 5
    init: str = "models/vlm-default"
    data: tuple[str, ...] = ()
    tasks: str = "seeds:0-899"
    init_seeds: int = 5
    max_steps: int = 50
    image_size: int = 224
    reflect_data: bool = True
    lora: bool = False
    lora_rank: int = 16
    epochs: float = 1.0
    batch_size: int = 16
    lr: float = 1e-4
    tower_lr: float | None = None  # the vision tower's own learning rate (None: lr)
    readout_weight: float = 0.0  # the colour-list read-out's auxiliary loss (train-vlm --readout-weight)
    train_threads: int = 1
    max_examples: int = 0
    expert_examples: int = 0  # expert examples drawn into each round's training set (0: all of --data)
    checkpoint_every: int = 200
    held_out_from: int = 900
    eval_examples: int = 500
    eval_tasks: int = 10
    eval_seeds: int = 1
    eval_modes: tuple[str, ...] | None = None  # None: propose + reflect-sim (propose only with --no-reflect-data)
    eval_max_steps: int = 50
    eval_concurrency: int = 1
    vlm_url: str | None = None
    sim_urls: tuple[str, ...] = ()
    dynamics_url: str | None = None  # reflect-diffusion evaluation: a dynamics_server, else a checkpoint in process
    dynamics_checkpoint: str | None = None  # None: the dynamics server settings' (models/dynamics-default)
    seed: int = 0
    poll_s: float = 0.5
    rollout_timeout_s: float = 0.0  # 0: wait as long as it takes

    # fields that may change between a run and its resumption
    RESUMABLE_CHANGES = ("iterations", "workers", "vlm_url", "sim_urls", "dynamics_url", "train_threads",
                         "eval_concurrency", "poll_s", "rollout_timeout_s", "checkpoint_every")

    def __post_init__(self) -> None:
        set_ = lambda name, value: object.__setattr__(self, name, value)  # noqa: E731
        set_("out_dir", _absolute(self.out_dir))
        set_("init", _absolute(self.init))
        set_("data", tuple(_absolute(d) for d in self.data))
        set_("sim_urls", tuple(self.sim_urls))
        if self.dynamics_checkpoint is not None:
            set_("dynamics_checkpoint", _absolute(self.dynamics_checkpoint))
        if self.eval_modes is not None:
            set_("eval_modes", tuple(self.eval_modes))
        checks = [
            (self.iterations >= 1, f"iterations must be >= 1, got {self.iterations}"),
            (self.trajectories >= 1, f"trajectories must be >= 1, got {self.trajectories}"),
            (self.workers >= 0, f"workers must be >= 0 (0: external workers), got {self.workers}"),
            (0.0 <= self.p <= 1.0, f"p must be in [0, 1], got {self.p}"),
            (self.horizon >= 1, f"horizon must be >= 1, got {self.horizon}"),
            (1 <= self.max_steps <= 500, f"max_steps must be 1..500, got {self.max_steps}"),
            (self.init_seeds >= 1, f"init_seeds must be >= 1, got {self.init_seeds}"),
            (self.eval_tasks >= 0, f"eval_tasks must be >= 0 (0: no evaluation), got {self.eval_tasks}"),
            (1 <= self.eval_seeds <= 5, f"eval_seeds must be 1..5, got {self.eval_seeds}"),
            (self.epochs > 0, f"epochs must be > 0, got {self.epochs}"),
            (self.expert_examples >= 0, f"expert_examples must be >= 0 (0: all), got {self.expert_examples}"),
            (Path(self.init).is_dir(), f"--init {self.init} is not a checkpoint directory"),
        ]
        checks += [(Path(d).exists(), f"--data {d} does not exist (expected a `reflectvlm collect` output)")
                   for d in self.data]
        if self.dynamics_checkpoint is not None:
            checks.append((Path(self.dynamics_checkpoint).is_dir(),
                           f"--dynamics-checkpoint {self.dynamics_checkpoint} is not a checkpoint directory"))
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        _check_modes(self.modes)
        bad = [s for s in self.task_seeds() if is_held_out(s, self.held_out_from)]
        if bad:
            raise ValueError(f"--tasks {self.tasks} has held-out seeds ({bad[:3]}...; held out: "
                             f"{self.held_out_from}-999 and the evaluation range): DAgger rolls out on training "
                             f"boards only")

    @property
    def name(self) -> str:
        return Path(self.out_dir).name

    @property
    def run_key(self) -> str:
        """The run part of every job key: the name and a hash of the directory, so two
        runs with one name in different directories never share jobs."""
        return f"{self.name}.{hashlib.sha1(self.out_dir.encode()).hexdigest()[:8]}"

    @property
    def modes(self) -> tuple[str, ...]:
        if self.eval_modes is not None:
            return self.eval_modes
        return DEFAULT_EVAL_MODES if self.reflect_data else ("propose",)

    def task_seeds(self) -> list[int]:
        from services.sim_worker.assembly.tasksets import task_set

        return task_set(self.tasks)

    def to_json(self) -> dict:
        out = asdict(self)
        out["eval_modes"] = list(self.modes)
        return out

    def fingerprint(self) -> str:
        fields_ = {k: v for k, v in self.to_json().items() if k not in self.RESUMABLE_CHANGES}
        return hashlib.sha256(json.dumps(fields_, sort_keys=True).encode()).hexdigest()[:16]

    def command(self) -> str:
        """The ``reflectvlm dagger`` command line that makes this request."""
        d = DaggerConfig.__dataclass_fields__
        parts = ["reflectvlm", "dagger", "--out", self.out_dir]
        flags = {"iterations": "--iterations", "trajectories": "--trajectories", "workers": "--workers", "p": "--p",
                 "horizon": "--horizon", "init": "--init", "tasks": "--tasks", "init_seeds": "--init-seeds",
                 "max_steps": "--max-steps", "image_size": "--image-size", "lora_rank": "--lora-rank",
                 "epochs": "--epochs", "batch_size": "--batch-size", "lr": "--lr", "tower_lr": "--tower-lr",
                 "readout_weight": "--readout-weight", "train_threads": "--train-threads",
                 "max_examples": "--max-examples", "expert_examples": "--expert-examples",
                 "checkpoint_every": "--checkpoint-every",
                 "held_out_from": "--held-out-from", "eval_examples": "--eval-examples",
                 "eval_tasks": "--eval-tasks", "eval_seeds": "--eval-seeds", "eval_max_steps": "--eval-max-steps",
                 "eval_concurrency": "--eval-concurrency", "seed": "--seed"}
        for name, flag in flags.items():
            value = getattr(self, name)
            if value != d[name].default:
                parts += [flag, str(value)]
        for item in self.data:
            parts += ["--data", item]
        if not self.reflect_data:
            parts.append("--no-reflect-data")
        if self.lora:
            parts.append("--lora")
        if self.eval_modes is not None:
            parts += ["--eval-modes", ",".join(self.eval_modes)]
        if self.vlm_url:
            parts += ["--vlm-url", self.vlm_url]
        for url in self.sim_urls:
            parts += ["--sim-url", url]
        if self.dynamics_url:
            parts += ["--dynamics-url", self.dynamics_url]
        if self.dynamics_checkpoint:
            parts += ["--dynamics-checkpoint", self.dynamics_checkpoint]
        return shlex.join(parts)


@dataclass
class DaggerHooks:
    """Test hooks: ``after_phase(iteration, phase)`` runs after each phase is recorded."""

    after_phase: Callable[[int, str], None] | None = None


# ------------------------------------------------------------------------ the state


class DaggerState:
    """``state.json``: the run's config and, per iteration, each finished phase with
    what it produced. Rewritten atomically after every change."""

    def __init__(self, path: Path, data: dict):
        self.path = path
        self.data = data

    @classmethod
    def open(cls, config: DaggerConfig) -> DaggerState:
        path = Path(config.out_dir) / STATE_FILE
        if path.exists():
            try:
                data = json.loads(path.read_text())
            except json.JSONDecodeError as exc:
                raise DaggerError(f"{path} is not valid JSON ({exc}); fix or delete it") from exc
            if data.get("exported"):
                raise DaggerError(f"{config.out_dir} is an export of the DAgger run {data['exported']['from']}: it "
                                  "keeps the checkpoints and evaluations, not the rollouts and datasets, so it takes "
                                  "more evaluations (reflectvlm dagger-eval), not more iterations; resume the run "
                                  "itself instead")
            if data.get("fingerprint") != config.fingerprint():
                before = data.get("config", {})
                now = json.loads(json.dumps(config.to_json()))  # tuples as JSON lists, like the file
                changed = sorted(k for k, v in now.items() if k not in config.RESUMABLE_CHANGES and before.get(k) != v)
                raise DaggerError(f"{config.out_dir} holds a DAgger run with other settings (changed: "
                                  f"{', '.join(changed) or 'format'}); rerun it with its own settings "
                                  f"({data.get('command', '?')}) or choose another --out")
            data["config"] = config.to_json()  # resumable fields may have changed
        else:
            data = {"version": STATE_VERSION, "run": config.name, "run_key": config.run_key,
                    "fingerprint": config.fingerprint(), "config": config.to_json(), "iterations": {},
                    "created_at": _now()}
        data.update(command=config.command(), status="running", error=None, pid=os.getpid(),
                    host=socket.gethostname())
        state = cls(path, data)
        state.save()
        return state

    def iteration(self, k: int) -> dict:
        return self.data["iterations"].setdefault(str(k), {"phases": {}})

    def phases(self, k: int) -> dict:
        """Iteration k's finished phases (empty when none; the state is not changed)."""
        return self.data["iterations"].get(str(k), {}).get("phases", {})

    def done(self, k: int, phase: str) -> bool:
        return phase in self.phases(k)

    def info(self, k: int, phase: str) -> dict:
        return self.phases(k)[phase]

    def mark(self, k: int, phase: str, **info: Any) -> None:
        self.iteration(k)["phases"][phase] = {"at": _now(), **info}
        self.save()

    def save(self) -> None:
        self.data["updated_at"] = _now()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(self.path, (json.dumps(self.data, indent=2) + "\n").encode())


def _now() -> float:
    return round(time.time(), 3)


def _write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, (json.dumps(data, indent=2) + "\n").encode())


# --------------------------------------------------------------------- helpers


def iteration_dir(config: DaggerConfig, k: int) -> Path:
    return Path(config.out_dir) / f"iter_{k}"


def checkpoint_dir(config: DaggerConfig, k: int) -> Path:
    return iteration_dir(config, k) / "checkpoint"


def policy_checkpoint(config: DaggerConfig, k: int) -> Path:
    """The policy that rolls out in iteration k: ``--init``, then the previous iteration's."""
    return Path(config.init) if k == 1 else checkpoint_dir(config, k - 1)


def sample_jobs(config: DaggerConfig, k: int, checkpoint: Path, model_version: str | None) -> list[RolloutJob]:
    """Iteration k's N jobs: distinct boards (while there are enough), a seeded init
    seed each; the same config and k always give the same jobs."""
    rng = random.Random(f"dagger:{config.seed}:{k}")
    seeds = config.task_seeds()
    if config.trajectories <= len(seeds):
        pairs = [(s, rng.randrange(config.init_seeds)) for s in rng.sample(seeds, config.trajectories)]
    else:
        population = [(s, i) for s in seeds for i in range(config.init_seeds)]
        if config.trajectories > len(population):
            raise ValueError(f"{config.trajectories} trajectories, but {config.tasks} x {config.init_seeds} init seeds "
                             f"has only {len(population)} distinct (task, init_seed) pairs")
        pairs = rng.sample(population, config.trajectories)
    out = str(iteration_dir(config, k) / "rollouts")
    return [RolloutJob(run=config.run_key, iteration=k, task_seed=s, init_seed=i, checkpoint=str(checkpoint),
                       out_dir=out, p=config.p, horizon=config.horizon, max_steps=config.max_steps,
                       image_size=config.image_size, model_version=model_version, seed=config.seed)
            for s, i in sorted(pairs)]


def _jobs_of(state: DaggerState, k: int) -> list[RolloutJob]:
    return [RolloutJob.from_json(j) for j in state.info(k, "enqueue")["jobs"]]


def is_adapter(path: Path) -> bool:
    return (Path(path) / "adapter_config.json").exists()


def merged_copy(adapter: Path, out: Path) -> Path:
    """A full checkpoint of a LoRA adapter merged into its base (a new adapter can
    only be trained over plain weights)."""
    from services.vlm_server.model import VLMPolicy

    if (out / "config.json").exists():
        return out
    policy = VLMPolicy.load(adapter)
    merged = policy.model.merge_and_unload()
    tmp = out.with_name(out.name + ".tmp")
    VLMPolicy(merged, policy.processor, policy.model_version).save(tmp)
    os.replace(tmp, out)
    return out


# ------------------------------------------------------------------ the VLM server


def served_version(vlm_url: str, timeout: float = 10.0, token: str | None = None) -> str | None:
    import httpx

    from .clients import bearer_headers

    resp = httpx.get(f"{vlm_url.rstrip('/')}/v1/models", timeout=timeout, headers=bearer_headers(token))
    resp.raise_for_status()
    data = resp.json().get("data") or []
    return data[0]["id"] if data else None


def reload_vlm(vlm_url: str, checkpoint: Path, expected_version: str | None = None, timeout: float = 600.0,
               attempts: int = 5, token: str | None = None) -> dict:
    """Make the VLM server at ``vlm_url`` serve ``checkpoint`` (``POST /admin/reload``,
    with ``token`` as the bearer token when given), unless it already does; returns
    ``{model_version, previous_version, reloaded}``."""
    import httpx

    from .clients import bearer_headers

    url = vlm_url.rstrip("/")
    try:
        current = served_version(url, token=token)
    except httpx.HTTPStatusError as exc:
        if exc.response.status_code == 401:
            raise DaggerError(f"the VLM server at {url} refused the bearer token (401): set "
                              "REFLECTVLM_WORKER_SERVICE_AUTH_TOKEN to its REFLECTVLM_VLM_AUTH_TOKEN") from exc
        raise DaggerError(f"the VLM server at {url} answered GET /v1/models with {exc.response.status_code}: "
                          f"{exc.response.text[:300]}") from exc
    except httpx.HTTPError as exc:
        raise DaggerError(f"the VLM server at {url} does not answer GET /v1/models ({exc}); start it "
                          "(reflectvlm serve vlm-server) or drop --vlm-url") from exc
    if expected_version and current == expected_version:
        return {"model_version": current, "previous_version": current, "reloaded": False}
    last = ""
    for attempt in range(attempts):
        try:
            resp = httpx.post(f"{url}/admin/reload", json={"checkpoint": str(checkpoint)}, timeout=timeout,
                              headers=bearer_headers(token))
        except httpx.HTTPError as exc:
            last = f"{type(exc).__name__}: {exc}"
        else:
            if resp.status_code == 200:
                body = resp.json()
                if expected_version and body["model_version"] != expected_version:
                    raise DaggerError(f"the VLM server at {url} loaded {checkpoint} as {body['model_version']!r}, "
                                      f"expected {expected_version!r}: does it see the same files?")
                return {**body, "reloaded": True}
            if resp.status_code != 409:  # 409: another reload is running
                raise DaggerError(f"the VLM server at {url} refused to load {checkpoint}: {resp.status_code} "
                                  f"{resp.text[:300]}")
            last = "409 another reload is in progress"
        time.sleep(min(10.0, 0.5 * 2**attempt))
    raise DaggerError(f"could not reload the VLM server at {url} with {checkpoint}: {last}")


# --------------------------------------------------------------------- local workers


class LocalWorkers:
    """``reflectvlm worker`` child processes for the rollout phase (restarted when one
    dies, up to ``restarts`` times in all)."""

    def __init__(self, count: int, settings: WorkerSettings, log_dir: Path, restarts: int = 3, name: str = "dagger"):
        self.name = re.sub(r"[^A-Za-z0-9_.\-]", "_", name)
        self.count = count
        self.settings = settings
        self.log_dir = log_dir
        self.restarts_left = restarts * max(1, count)
        self.procs: list[Any] = []
        self._started = 0

    def _spawn(self) -> Any:
        from .processes import spawn_process

        self._started += 1
        cmd = [sys.executable, "-m", "orchestrator.cli", "worker", "--queue", self.settings.queue, "--name",
               f"{self.name}-w{self._started}"]
        env = dict(os.environ, **self.settings.to_env())
        log = self.log_dir / f"worker-{self._started}.log"
        return spawn_process(f"worker-{self._started}", cmd, "", log, env, new_session=True, die_with_parent=True)

    def start(self) -> None:
        self.procs = [self._spawn() for _ in range(self.count)]
        logger.info("started %d local worker(s); logs in %s", self.count, self.log_dir)

    def check(self) -> None:
        """Replace a worker that exited; raise when it keeps happening."""
        from .processes import log_tail

        for index, proc in enumerate(self.procs):
            if proc.alive:
                continue
            tail = log_tail(proc.log_path)
            if self.restarts_left <= 0:
                raise DaggerError(f"local worker {proc.name} exited with {proc.process.returncode} (and others before "
                                  f"it); see {proc.log_path}:\n{tail}")
            self.restarts_left -= 1
            logger.warning("local worker %s exited with %s; starting another. Its log ends:\n%s", proc.name,
                           proc.process.returncode, tail)
            self.procs[index] = self._spawn()

    def stop(self) -> None:
        for proc in self.procs:
            proc.stop(timeout=15.0)
        self.procs = []


# ------------------------------------------------------------------------- phases


class _Phases:
    def __init__(self, config: DaggerConfig, settings: WorkerSettings, state: DaggerState, hooks: DaggerHooks,
                 progress: bool):
        self.config = config
        self.settings = settings
        self.state = state
        self.hooks = hooks
        self.progress = progress
        self.queue = JobQueue(settings)

    def run(self) -> dict:
        for k in range(1, self.config.iterations + 1):
            for phase in PHASES:
                if self.state.done(k, phase):
                    continue
                logger.info("iteration %d: %s", k, phase)
                info = getattr(self, f"_{phase}")(k)
                self.state.mark(k, phase, **info)
                if self.hooks.after_phase is not None:
                    self.hooks.after_phase(k, phase)
            self._write_iteration_summary(k)
        return self._write_run_summary()

    # 1 ---------------------------------------------------------------------------

    def _policy(self, k: int) -> tuple[Path, str]:
        from services.vlm_server.model import checkpoint_version

        path = policy_checkpoint(self.config, k)
        if not path.is_dir():
            raise DaggerError(f"iteration {k}'s policy {path} does not exist")
        return path, checkpoint_version(path)

    def _serve(self, checkpoint: Path, version: str) -> dict | None:
        if not self.config.vlm_url:
            return None
        answer = reload_vlm(self.config.vlm_url, checkpoint, version, token=self.settings.service_token())
        if answer["reloaded"]:
            logger.info("the VLM server at %s now serves %s", self.config.vlm_url, answer["model_version"])
        return answer

    def _enqueue(self, k: int) -> dict:
        from .rollouts import is_complete, job_path

        checkpoint, version = self._policy(k)
        self._serve(checkpoint, version)  # the workers ask for this version
        jobs = sample_jobs(self.config, k, checkpoint, version)
        todo = [j for j in jobs if not is_complete(job_path(j))]
        report = self.queue.enqueue(todo)
        logger.info("iteration %d: %d job(s) enqueued, %d already there, %d complete on disk", k, len(report.new),
                    len(report.existing), len(jobs) - len(todo))
        return {"jobs": [j.to_json() for j in jobs], "policy": str(checkpoint), "policy_version": version,
                "new": len(report.new), "existing": len(report.existing), "complete": len(jobs) - len(todo),
                "queue": self.settings.queue}

    # 2 ---------------------------------------------------------------------------

    def _rollouts(self, k: int) -> dict:
        from tqdm import tqdm

        from .rollouts import complete_jobs, is_complete, remove_staging

        jobs = _jobs_of(self.state, k)
        info = self.state.info(k, "enqueue")
        self._serve(Path(info["policy"]), info["policy_version"])
        out_dir = Path(jobs[0].out_dir)
        by_id = {j.job_id: j for j in jobs}
        names = {j.job_id: j.dir_name for j in jobs}
        # a rerun gives jobs that failed for good all their retries again
        done = complete_jobs(out_dir, names.values())
        pending = [j for j in jobs if j.dir_name not in done]
        states = self._statuses([j.job_id for j in pending])
        again = [i for i, s in states.items() if s.status in TERMINAL_FAILURES]
        if again:
            logger.info("iteration %d: %d job(s) failed before; enqueueing them again", k, len(again))
            self.queue.enqueue([by_id[i] for i in again], replace=again)
        workers = None
        settings = self.settings
        overrides: dict[str, Any] = {}
        if self.config.vlm_url:
            overrides["vlm_url"] = self.config.vlm_url
        if self.config.sim_urls:
            overrides["sim_urls"] = list(self.config.sim_urls)
        if overrides:
            settings = settings.model_copy(update=overrides)
        started = time.monotonic()
        failed: dict[str, str] = {}
        last_note = started
        if self.config.workers and pending:
            workers = LocalWorkers(self.config.workers, settings, Path(self.config.out_dir) / "logs",
                                   name=f"{self.config.name}-i{k}")
            workers.start()
        bar = tqdm(total=len(jobs), desc=f"iter {k} rollouts", unit="job", disable=not self.progress,
                   initial=len(done))
        lost_since: float | None = None
        resent: dict[str, int] = {}
        last_shown: tuple[int, int, int] | None = None
        try:
            while True:
                done = complete_jobs(out_dir, names.values())
                waiting = [i for i in by_id if names[i] not in done]
                try:
                    self.queue.maintain()
                    states = self.queue.statuses(waiting) if waiting else {}
                    if lost_since is not None:
                        logger.warning("Redis answers again")
                        lost_since = None
                except QueueUnavailable as exc:
                    if lost_since is None:
                        lost_since = time.monotonic()
                        logger.warning("%s; waiting for it (finished jobs are counted from disk)", exc)
                    states = {}
                failed = {i: (s.error or s.status) for i, s in states.items() if s.status in TERMINAL_FAILURES}
                # (looked at again on disk: a job may have completed since the scan above)
                missing = [i for i, s in states.items() if s.status == MISSING and not is_complete(out_dir / names[i])]
                no_output = [i for i, s in states.items()
                             if s.status == "finished" and not is_complete(out_dir / names[i])]
                for i in no_output:
                    resent[i] = resent.get(i, 0) + 1
                    if resent[i] > 2:
                        raise DaggerError(
                            f"job {i} finished ({states[i].result}) but {out_dir / names[i]} is not complete here: "
                            "workers and this loop must see the same run directory (a shared volume) at the same path")
                lost = missing + no_output
                if lost:  # Redis lost them (restarted without persistence), or their output was deleted
                    logger.warning("iteration %d: %d job(s) not in Redis or without output; enqueueing them again: %s",
                                   k, len(lost), ", ".join(sorted(lost)[:5]))
                    try:
                        self.queue.enqueue([by_id[i] for i in lost], replace=no_output)
                    except QueueUnavailable as exc:
                        logger.warning("%s", exc)
                shown = (len(done), len(failed), len(waiting))
                if shown != last_shown:
                    last_shown = shown
                    bar.n = len(done)
                    bar.set_postfix_str(f"{len(failed)} failed, {len(waiting) - len(failed)} waiting")
                if len(done) + len(failed) >= len(jobs) and not lost:
                    break
                if workers is not None:
                    workers.check()
                now = time.monotonic()
                if now - last_note > 30:
                    last_note = now
                    self._note_workers(workers)
                if self.config.rollout_timeout_s and now - started > self.config.rollout_timeout_s:
                    raise DaggerError(f"iteration {k}: rollouts not finished after "
                                      f"{self.config.rollout_timeout_s:.0f} s "
                                      f"({len(done)} complete, {len(failed)} failed, {len(waiting)} waiting); rerun "
                                      "the same command to go on waiting")
                time.sleep(self.config.poll_s)
        finally:
            bar.close()
            if workers is not None:
                workers.stop()
        wall = time.monotonic() - started
        stale = remove_staging(out_dir)
        if not done:
            first = next(iter(failed.values()), "no job completed")
            raise DaggerError(f"iteration {k}: all {len(jobs)} rollout jobs failed; the first error:\n{first}")
        if failed:
            logger.warning("iteration %d: %d of %d rollout jobs failed for good (kept in the failed registry with "
                           "their errors)", k, len(failed), len(jobs))
        return {"complete": len(done), "failed": [{"job_id": i, "error": e[-2000:]} for i, e in sorted(failed.items())],
                "wall_s": round(wall, 2), "rollouts_per_min": round(60 * len(done) / wall, 2) if wall > 0 else None,
                "stale_staging_removed": len(stale), "workers": self.config.workers}

    def _statuses(self, ids: list[str]) -> dict:
        return self.queue.statuses(ids) if ids else {}

    def _note_workers(self, workers: LocalWorkers | None) -> None:
        if workers is not None:
            return
        try:
            count = self.queue.workers()
        except QueueUnavailable:
            return
        if count == 0:
            logger.warning("no worker is listening on queue %s: start `reflectvlm worker --queue %s` (same "
                           "REFLECTVLM_WORKER_REDIS_URL), or run this command with --workers N", self.settings.queue,
                           self.settings.queue)

    # 3 ---------------------------------------------------------------------------

    def _aggregate(self, k: int) -> dict:
        from .rollouts import aggregate, filter_dataset

        kinds = KINDS if self.config.reflect_data else ("propose",)
        jobs = _jobs_of(self.state, k)
        manifest = aggregate(Path(jobs[0].out_dir), [j.dir_name for j in jobs],
                             iteration_dir(self.config, k) / "dataset",
                             kinds, id_prefix=f"i{k}_")
        expert = []
        for index, source in enumerate(self.config.data):
            if self.config.reflect_data:
                expert.append(source)
                continue
            copy = Path(self.config.out_dir) / "expert_data" / str(index)
            if not (copy / LLAVA_FILE).exists():
                filter_dataset(Path(source), copy, kinds)
            expert.append(str(copy))
        sources = expert + [str(iteration_dir(self.config, i) / "dataset") for i in range(1, k + 1)]
        return {"dataset": manifest, "train_data": sources, "expert_data": expert, "kinds": list(kinds)}

    # 4 ---------------------------------------------------------------------------

    def _train(self, k: int) -> dict:
        from services.vlm_server.train import TrainConfig, train

        c = self.config
        out = checkpoint_dir(c, k)
        record_file = out / "training_record.json"
        if not record_file.exists():  # else: trained, and the crash came before the state was saved
            init = Path(self.state.info(k, "enqueue")["policy"])
            if is_adapter(init):
                init = merged_copy(init, iteration_dir(c, k) / "init_merged")
            aggregated = self.state.info(k, "aggregate")
            config = TrainConfig(data=list(aggregated["train_data"]), out=str(out),
                                 init=str(init), lora=c.lora, lora_rank=c.lora_rank, epochs=c.epochs,
                                 batch_size=c.batch_size, lr=c.lr, tower_lr=c.tower_lr,
                                 readout_weight=c.readout_weight, held_out_from=c.held_out_from,
                                 eval_examples=c.eval_examples, seed=c.seed + k, threads=c.train_threads,
                                 max_examples=c.max_examples, checkpoint_every=c.checkpoint_every,
                                 replay_data=list(aggregated["expert_data"]), replay_examples=c.expert_examples)
            train(config, progress=self.progress)
        record = json.loads(record_file.read_text())
        from services.vlm_server.model import checkpoint_version

        return {"checkpoint": str(out), "model_version": checkpoint_version(out), "steps": record["steps"],
                "final_loss": record["final_loss"], "train_seconds": record["train_seconds"],
                "train_examples": record["data"]["train_examples"], "kinds": record["data"]["kinds"],
                "held_out": {k_: record["held_out"].get(k_) for k_ in ("states", "accuracy", "exact_match")}}

    # 5 ---------------------------------------------------------------------------

    def _reload(self, k: int) -> dict:
        if not self.config.vlm_url:
            return {"skipped": "no --vlm-url: nothing serves the checkpoint; evaluation loads it in process"}
        train_info = self.state.info(k, "train")
        answer = reload_vlm(self.config.vlm_url, Path(train_info["checkpoint"]), train_info["model_version"],
                            token=self.settings.service_token())
        return {"vlm_url": self.config.vlm_url, **answer}

    # 6 ---------------------------------------------------------------------------

    def _evaluate(self, k: int) -> dict:
        if not self.config.eval_tasks:
            return {"skipped": "--eval-tasks 0"}
        train_info = self.state.info(k, "train")
        return evaluate_policy(Path(train_info["checkpoint"]), train_info["model_version"],
                               EvalSpec.of_config(self.config), iteration_dir(self.config, k) / "eval",
                               self.settings, self.progress)

    # summaries -------------------------------------------------------------------

    def _write_iteration_summary(self, k: int) -> dict:
        return write_iteration_summary(self.state, k)

    def _write_run_summary(self) -> dict:
        return write_run_summary(self.state)


def run_dagger(config: DaggerConfig, settings: WorkerSettings, hooks: DaggerHooks | None = None,
               progress: bool = True) -> dict:
    """Run (or resume) the DAgger loop; returns the run summary (also ``summary.json``)."""
    Path(config.out_dir).mkdir(parents=True, exist_ok=True)
    state = DaggerState.open(config)
    try:
        summary = _Phases(config, settings, state, hooks or DaggerHooks(), progress).run()
    except BaseException as exc:
        state.data.update(status="failed" if isinstance(exc, Exception) else "interrupted",
                          error=f"{type(exc).__name__}: {exc}")
        state.save()
        raise
    state.data.update(status="completed", error=None)
    state.save()
    return summary


# ------------------------------------------------------------------- the evaluation

# what an iteration's evaluation keeps per mode (the rest stays in its eval_dir)
MODE_FIELDS = ("success_rate", "success_std", "success_by_seed", "episodes", "completed", "failed", "steps_mean",
               "model_versions")


@dataclass(frozen=True)
class EvalSpec:
    """How a DAgger checkpoint is evaluated: which modes on the first ``tasks`` tasks of
    eval100, with which clients (URLs, else everything in process)."""

    modes: tuple[str, ...]
    tasks: int
    seeds: int = 1
    max_steps: int = 50
    concurrency: int = 1
    threads: int = 1
    horizon: int | None = None  # None: the run's (add_evaluation), else the planners' default
    vlm_url: str | None = None
    sim_urls: tuple[str, ...] = ()
    dynamics_urls: tuple[str, ...] = ()  # reflect-diffusion: dynamics servers, else a checkpoint in process
    dynamics_checkpoint: str | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "modes", tuple(self.modes))
        if self.dynamics_checkpoint is not None:
            object.__setattr__(self, "dynamics_checkpoint", _absolute(self.dynamics_checkpoint))
        if not self.modes:
            raise ValueError("at least one eval mode is needed")
        _check_modes(self.modes)
        if not 1 <= self.tasks <= 100:
            raise ValueError(f"eval tasks must be 1..100 (the first N tasks of eval100), got {self.tasks}")
        if not 1 <= self.seeds <= 5:
            raise ValueError(f"eval seeds must be 1..5, got {self.seeds}")
        if self.dynamics_checkpoint is not None and not Path(self.dynamics_checkpoint).is_dir():
            raise ValueError(f"dynamics checkpoint {self.dynamics_checkpoint} is not a checkpoint directory")

    @classmethod
    def of_config(cls, c: DaggerConfig) -> EvalSpec:
        return cls(modes=c.modes, tasks=c.eval_tasks, seeds=c.eval_seeds, max_steps=c.eval_max_steps,
                   concurrency=c.eval_concurrency, threads=c.train_threads, horizon=c.horizon, vlm_url=c.vlm_url,
                   sim_urls=c.sim_urls, dynamics_urls=(c.dynamics_url,) if c.dynamics_url else (),
                   dynamics_checkpoint=c.dynamics_checkpoint)


def _check_modes(modes: Sequence[str]) -> None:
    from .planners import PLANNERS

    unknown = [m for m in modes if m not in PLANNERS]
    if unknown:
        raise ValueError(f"unknown eval mode(s) {unknown}; registered modes: {', '.join(sorted(PLANNERS))}")


def evaluate_policy(checkpoint: Path, version: str, spec: EvalSpec, out_dir: Path, settings: WorkerSettings,
                    progress: bool = True) -> dict:
    """:func:`orchestrator.evaluate.evaluate` of one checkpoint into ``out_dir`` (episodes
    already there are not run again); the per-mode figures an iteration keeps."""
    from services.sim_worker.assembly.tasksets import EVAL_INIT_SEEDS, eval_task_seeds

    from .evaluate import evaluate
    from .planners import create_planner
    from .planners.vlm import DEFAULT_HORIZON

    closers: list[Callable[[], None]] = []
    calls = settings.client_options()  # the workers' timeout, retries and token
    try:
        if spec.sim_urls:
            from .clients import HttpSimClient

            make_sim = lambda: HttpSimClient(list(spec.sim_urls), **calls)  # noqa: E731
        else:
            from services.sim_worker.simulator import Simulator

            shared = Simulator(cache_size=8)
            closers.append(shared.close)
            make_sim = lambda: shared  # noqa: E731
        if spec.vlm_url:
            from .clients import HttpPolicyClient

            reload_vlm(spec.vlm_url, checkpoint, version, token=calls["token"])
            make_policy = lambda: HttpPolicyClient(spec.vlm_url, **calls)  # noqa: E731
        else:
            import torch

            from services.vlm_server.service import LocalPolicy

            torch.set_num_threads(spec.threads)
            local = LocalPolicy.load(checkpoint)
            make_policy = lambda: local  # noqa: E731
        make_dynamics = _dynamics(spec, calls) if "reflect-diffusion" in spec.modes else (lambda: None)

        horizon = DEFAULT_HORIZON if spec.horizon is None else spec.horizon

        def make_planner(mode: str):
            return create_planner(mode, sim=make_sim(), policy=make_policy(), dynamics=make_dynamics(),
                                  horizon=horizon, seed=0)

        summary = evaluate(list(spec.modes), eval_task_seeds(spec.tasks), list(EVAL_INIT_SEEDS[: spec.seeds]),
                           make_planner, make_sim, out_dir, concurrency=spec.concurrency, max_steps=spec.max_steps,
                           progress=progress, filmstrips=0)
    finally:
        for close in closers:
            close()
    return {"modes": kept_modes(summary), "eval_dir": str(out_dir)}


def kept_modes(summary: dict) -> dict:
    """The ``MODE_FIELDS`` of each mode of an :func:`orchestrator.evaluate.evaluate` summary."""
    return {mode: {key: m[key] for key in MODE_FIELDS} for mode, m in summary["modes"].items()}


def _dynamics(spec: EvalSpec, calls: dict[str, Any]) -> Callable[[], Any]:
    """The imagination of ``reflect-diffusion`` (the paper's "reflect w/ diffusion"
    row): the dynamics servers (one client per episode thread, round robin), else the
    checkpoint in process."""
    if spec.dynamics_urls:
        from .clients import HttpDynamicsClient

        return lambda: HttpDynamicsClient(list(spec.dynamics_urls), **calls)
    from services.common.settings import DynamicsServerSettings, load_settings
    from services.dynamics_server.service import LocalDynamics

    local = LocalDynamics.from_settings(load_settings(DynamicsServerSettings), spec.dynamics_checkpoint)
    return lambda: local


def evaluation_target(state: dict, run_dir: Path, k: int) -> tuple[Path, str]:
    """The checkpoint and version iteration k of a run (its ``state.json``) is
    evaluated with: ``--init`` for 0, else the iteration's, once it has finished."""
    from services.vlm_server.model import checkpoint_version

    config = state["config"]
    if k == 0:
        checkpoint = Path(config["init"])
        if not checkpoint.is_dir():
            raise DaggerError(f"iteration 0's policy (the run's --init) {checkpoint} is not a directory")
        return checkpoint, checkpoint_version(checkpoint)
    if k < 0:
        raise DaggerError(f"iterations are numbered 0 (the --init policy) to {config['iterations']}, got {k}")
    phases = DaggerState(run_dir / STATE_FILE, state).phases(k)
    if PHASES[-1] not in phases:
        raise DaggerError(f"iteration {k} of {run_dir} has not finished (phases done: {', '.join(phases) or 'none'}; "
                          f"the run has {config['iterations']}): resume the run first")
    recorded, version = Path(phases["train"]["checkpoint"]), phases["train"]["model_version"]
    beside = Path(run_dir) / f"iter_{k}" / "checkpoint"  # where an exported or moved run keeps it
    if not beside.is_dir() or beside.resolve() == recorded.resolve():
        return recorded, version
    found = checkpoint_version(beside)
    if found != version:
        raise DaggerError(f"{beside} is not the checkpoint iteration {k} trained: its weights are {found}, "
                          f"the run recorded {version}")
    return beside, version


def read_run_state(run_dir: Path) -> dict:
    """A DAgger run directory's ``state.json``, or a DaggerError saying it is none."""
    path = Path(run_dir) / STATE_FILE
    if not path.exists():
        raise DaggerError(f"{run_dir} holds no {STATE_FILE}: not a DAgger run directory")
    return json.loads(path.read_text())


def iterations_to_evaluate(state: dict, iterations: Sequence[int] | None) -> list[int]:
    """The iterations asked for, else the run's last."""
    return [state["config"]["iterations"]] if iterations is None else list(iterations)


def add_evaluation(run_dir: Path, iterations: Sequence[int] | None, spec: EvalSpec, settings: WorkerSettings,
                   progress: bool = True) -> dict:
    """Evaluate finished iterations of a DAgger run again, with more modes, tasks or
    seeds (``reflectvlm dagger-eval``); iteration 0 is the run's ``--init`` policy (the
    paper's BC column), None the run's last. Episodes go to ``iter_k/eval`` beside the
    loop's (those already there are not run again); an iteration's evaluation becomes
    every episode in that directory, and its summary, the run's summary and
    ``table.md`` are rewritten. The planners look ``spec.horizon`` steps ahead, else
    the run's H. Returns the run summary."""
    from .evaluate import SUMMARY, TABLE, load_results, markdown_table, summarize

    state = DaggerState(Path(run_dir) / STATE_FILE, read_run_state(run_dir))
    if _loop_running(state.data):
        raise DaggerError(f"the DAgger run in {run_dir} is running (pid {state.data['pid']}); add evaluations once "
                          "it has stopped, so that neither writes over the other's state")
    if spec.horizon is None:
        spec = replace(spec, horizon=state.data["config"]["horizon"])
    iterations = iterations_to_evaluate(state.data, iterations)
    targets = {k: evaluation_target(state.data, Path(run_dir), k) for k in iterations}  # all checked first
    for k, (checkpoint, version) in targets.items():
        out_dir = Path(run_dir) / f"iter_{k}" / "eval"
        logger.info("iteration %d: evaluating %s with %s on %d task(s)", k, checkpoint, ",".join(spec.modes),
                    spec.tasks)
        evaluate_policy(checkpoint, version, spec, out_dir, settings, progress)
        with _state_lock(Path(run_dir)):  # another dagger-eval of the run may have recorded its own meanwhile
            state = DaggerState(state.path, read_run_state(run_dir))
            everything = summarize(list(load_results(out_dir).values()))  # the loop's episodes and these
            (out_dir / SUMMARY).write_text(json.dumps(everything, indent=2) + "\n")
            (out_dir / TABLE).write_text(markdown_table(everything) + "\n")
            record = state.phases(k).get("evaluate", {})
            added = record.get("added", []) + [{"at": _now(), **asdict(spec)}]
            state.mark(k, "evaluate", modes=kept_modes(everything), eval_dir=str(out_dir), added=added)
            write_iteration_summary(state, k)
    with _state_lock(Path(run_dir)):
        return write_run_summary(DaggerState(state.path, read_run_state(run_dir)))


@contextmanager
def _state_lock(run_dir: Path) -> Iterator[None]:
    """Held while an evaluation reads, changes and writes the run's state, so that two
    ``dagger-eval`` processes on one run (say, two iterations at once) keep both records."""
    import fcntl

    with open(run_dir / STATE_LOCK_FILE, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def export_run(run_dir: Path, out_dir: Path) -> dict:
    """Copy what a run's results stand on into ``out_dir`` (``reflectvlm dagger-export``):
    ``state.json``, the summaries and, for every finished iteration, its checkpoint
    (without the trainer's resume state) and its evaluation episodes. About 2 MB an
    iteration with the shipped model's size, against hundreds for the rollouts and
    datasets, which are left out. The export is a run directory that ``dagger-eval``
    adds evaluations to (episodes already there are not run again) and that
    ``dagger-table`` reads, so its cells can be checked and completed later, on
    another machine; it cannot be resumed with more iterations. Exporting again into
    an export of the same run adds the iterations it lacks and keeps those it holds as
    they are, with the evaluations added to it there (their checkpoints must be the
    same weights). Returns what was copied."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    state = read_run_state(run_dir)
    if _loop_running(state):
        raise DaggerError(f"the DAgger run in {run_dir} is running (pid {state['pid']}); export it once it has "
                          "stopped, so that the copy is of one state")
    if out_dir.resolve() == run_dir.resolve():
        raise DaggerError(f"the export must go to another directory than the run itself ({run_dir})")
    out_dir.mkdir(parents=True, exist_ok=True)
    with _state_lock(out_dir):  # a dagger-eval of an earlier export may be recording meanwhile
        return _export_into(run_dir, state, out_dir)


def _export_into(run_dir: Path, state: dict, out_dir: Path) -> dict:
    import shutil

    whole = DaggerState(run_dir / STATE_FILE, state)
    kept = [k for k in sorted(int(k) for k in state["iterations"]) if whole.done(k, PHASES[-1])]  # 0: evaluated
    earlier = _earlier_export(state, out_dir)
    held_records = earlier["iterations"] if earlier else {}  # kept as they are, with their evaluations
    held = sorted(int(k) for k in held_records)
    if earlier:
        _check_same_weights(whole, DaggerState(out_dir / STATE_FILE, earlier), [k for k in held if k in kept])
    added = [k for k in kept if k not in held]
    files: list[Path] = []
    for k in added:
        iteration = Path(f"iter_{k}")
        files.append(iteration / SUMMARY_FILE)
        for part in ("checkpoint", "eval"):
            source = run_dir / iteration / part
            if source.is_dir():  # the checkpoint's own files; resume/ is the trainer's, not the model's
                chosen = source.iterdir() if part == "checkpoint" else source.rglob("*")
                files += [f.relative_to(run_dir) for f in sorted(chosen) if f.is_file()]
    files = [name for name in files if (run_dir / name).is_file()]
    for name in files:
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(run_dir / name, out_dir / name)
    iterations = {**{str(k): state["iterations"][str(k)] for k in added}, **held_records}
    iterations = dict(sorted(iterations.items(), key=lambda item: int(item[0])))
    exported = (earlier or state).get("exported") or {"from": str(run_dir.resolve())}
    exported = {**exported, "at": _now(), "iterations": [int(k) for k in iterations]}
    merged = DaggerState(out_dir / STATE_FILE, {**state, "iterations": iterations, "status": "exported", "pid": None,
                                                "exported": exported})
    merged.save()
    write_run_summary(merged)
    files += [Path(STATE_FILE), Path(SUMMARY_FILE), Path(TABLE_FILE)]
    return {"out": str(out_dir), "from": exported["from"], "iterations": added, "kept": held,
            "files": len(files), "bytes": sum((out_dir / name).stat().st_size for name in files)}


def _earlier_export(state: dict, out_dir: Path) -> dict | None:
    """The state of the export already in ``out_dir``, None when there is none; a
    DaggerError when the directory holds something else."""
    if not (out_dir / STATE_FILE).exists():
        return None
    earlier = read_run_state(out_dir)
    if not earlier.get("exported"):
        raise DaggerError(f"{out_dir} holds a DAgger run, not an export: export to another directory")
    if earlier.get("fingerprint") != state.get("fingerprint"):
        raise DaggerError(f"{out_dir} is an export of another DAgger run ({earlier.get('command', '?')}): export "
                          "to another directory")
    return earlier


def _check_same_weights(run: DaggerState, export: DaggerState, iterations: Sequence[int]) -> None:
    """An iteration both hold must have trained the same weights in both, or the
    export's evaluations would stand beside another checkpoint's."""
    for k in iterations:
        if k == 0:
            continue
        ours, theirs = run.info(k, "train")["model_version"], export.info(k, "train")["model_version"]
        if ours != theirs:
            raise DaggerError(f"iteration {k} of the run trained {ours}, the export's iteration {k} holds {theirs}: "
                              "export this run to another directory")


# ---------------------------------------------------------------------- the summaries


def iteration_summary(state: DaggerState, k: int) -> dict:
    """Iteration k's record: what it rolled out, trained and scored, and its Table 1
    rows. Iteration 0 (an evaluation of ``--init`` added by ``dagger-eval``) has only
    the evaluation."""
    config = state.data["config"]
    reflect_data = bool(config["reflect_data"])
    phases = state.phases(k)
    evaluation = phases.get("evaluate", {})
    variants = {}
    for mode, m in evaluation.get("modes", {}).items():
        variants[variant_name(reflect_data, mode)] = {
            "mode": mode, "trained_with_reflect_data": reflect_data,
            "success_rate": m["success_rate"], "success_std": m["success_std"],
            "seeds": len(m["success_by_seed"]), "episodes": m["completed"]}
    summary = {"run": state.data["run"], "iteration": k, "trained_with_reflect_data": reflect_data}
    if k == 0:
        init = Path(config["init"])
        from services.vlm_server.model import checkpoint_version

        return {**summary, "policy": str(init), "policy_version": checkpoint_version(init) if init.is_dir() else None,
                "evaluation": evaluation, "variants": variants}
    enqueue, rollouts, aggregate_ = phases["enqueue"], phases["rollouts"], phases["aggregate"]
    return {
        **summary,
        "policy": enqueue["policy"],
        "policy_version": enqueue["policy_version"],
        "rollouts": {"jobs": len(enqueue["jobs"]), "complete": rollouts["complete"],
                     "failed": len(rollouts["failed"]), "wall_s": rollouts["wall_s"],
                     "rollouts_per_min": rollouts["rollouts_per_min"], "p": config["p"],
                     "horizon": config["horizon"]},
        "dataset": aggregate_["dataset"],
        "train_data": aggregate_["train_data"],
        "training": phases["train"],
        "reload": phases["reload"],
        "evaluation": evaluation,
        "variants": variants,
    }


def write_iteration_summary(state: DaggerState, k: int) -> dict:
    summary = iteration_summary(state, k)
    _write_json(state.path.parent / f"iter_{k}" / SUMMARY_FILE, summary)
    return summary


def write_run_summary(state: DaggerState) -> dict:
    """``summary.json`` and ``table.md`` of the run: every finished iteration, and
    iteration 0 when it was evaluated."""
    config = state.data["config"]
    finished = [k for k in range(1, config["iterations"] + 1) if state.done(k, PHASES[-1])]
    if state.done(0, "evaluate"):
        finished.insert(0, 0)
    iterations = [iteration_summary(state, k) for k in finished]
    table = variant_table(iterations)
    summary = {"run": state.data["run"], "config": config, "command": state.data.get("command"),
               "iterations": iterations, "table": table}
    _write_json(state.path.parent / SUMMARY_FILE, summary)
    (state.path.parent / TABLE_FILE).write_text(table + "\n")
    return summary


# -------------------------------------------------------------------------- the table


def variant_name(reflect_data: bool, mode: str) -> str:
    """The paper's Table 1 name of (trained with reflect data?, test mode)."""
    for name, with_reflect, test_mode in VARIANTS:
        if (with_reflect, test_mode) == (reflect_data, mode):
            return name
    return f"{'trained w/' if reflect_data else 'trained w/o'} reflect data, tested {mode}"


def load_run(run_dir: Path) -> list[dict]:
    """The iteration summaries of a run directory (``iter_*/summary.json``)."""
    run_dir = Path(run_dir)
    files = sorted(run_dir.glob("iter_*/summary.json"), key=lambda p: int(p.parent.name.split("_")[1]))
    if not files:
        raise FileNotFoundError(f"{run_dir} holds no iteration summary (iter_*/summary.json): not a DAgger run, "
                                "or its first iteration has not finished")
    return [json.loads(f.read_text()) for f in files]


def refused_percent(episodes: Iterable[dict]) -> float | None:
    """% of steps whose action the simulator refused (picking up with a full gripper,
    inserting with an empty one, lifting a piece another rests on): the states a
    policy trained on expert states alone never saw, which DAgger labels. None
    when there was no step."""
    steps = [s for episode in episodes for s in episode.get("steps", [])]
    return 100.0 * sum(not s.get("executed", True) for s in steps) / len(steps) if steps else None


def _success_cell(summary: dict, variant: dict) -> str:
    cell = f"{variant['success_rate']:.1f}"
    if variant.get("seeds", 1) > 1:
        cell += f" ± {variant['success_std']:.1f}"
    return cell


def _refused_cell(summary: dict, variant: dict) -> str:
    from .evaluate import load_results

    eval_dir = summary.get("evaluation", {}).get("eval_dir")
    rows = load_results(Path(eval_dir)).values() if eval_dir else ()
    value = refused_percent(r for r in rows if r["mode"] == variant["mode"])
    return "-" if value is None else f"{value:.1f}"


# what a Table 1 cell shows (dagger-table --metric NAME)
TABLE_METRICS: dict[str, Callable[[dict, dict], str]] = {"success": _success_cell, "refused": _refused_cell}


def variant_table(iterations: Sequence[dict], metric: str = "success") -> str:
    """Markdown: one row per variant (paper Table 1 order first), one column per
    iteration; a cell is the variant's ``metric`` (``TABLE_METRICS``): success % (±
    std over seeds when there are several), or ``refused_percent``; a cell whose episode
    count differs from the table's most common one shows it (``n=20``). ``iterations``
    may come from several runs (e.g. one with and one without ``--no-reflect-data``);
    a variant two runs both have is shown once per run."""
    if metric not in TABLE_METRICS:
        raise ValueError(f"unknown table metric {metric!r}; expected one of {', '.join(TABLE_METRICS)}")
    cell_of = TABLE_METRICS[metric]
    rows: dict[str, dict[int, str]] = {}
    owners: dict[str, set[str]] = {}
    for summary in iterations:
        for name in summary.get("variants", {}):
            owners.setdefault(name, set()).add(summary.get("run", "?"))
    columns = sorted({int(s["iteration"]) for s in iterations})
    counts = [v.get("episodes") for s in iterations for v in s.get("variants", {}).values() if v.get("episodes")]
    usual = max(set(counts), key=lambda n: (counts.count(n), n)) if counts else None  # a tie: the larger
    for summary in iterations:
        for name, v in summary.get("variants", {}).items():
            label = name if len(owners[name]) == 1 else f"{name} ({summary.get('run', '?')})"
            cell = cell_of(summary, v)
            if v.get("episodes") and v["episodes"] != usual:  # a cell measured on fewer (or more) episodes says so
                cell += f" (n={v['episodes']})"
            rows.setdefault(label, {})[int(summary["iteration"])] = cell
    order = [name for name, _, _ in VARIANTS]

    def rank(label: str) -> tuple[int, str]:
        base = label.split(" (")[0]
        return (order.index(base) if base in order else len(order), label)

    header = ["variant"] + [f"iter {k}" for k in columns]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for label in sorted(rows, key=rank):
        lines.append("| " + " | ".join([label] + [rows[label].get(k, "-") for k in columns]) + " |")
    if not rows:
        lines.append("| (no evaluated iteration yet) |" + " - |" * len(columns))
    return "\n".join(lines)


# --------------------------------------------------------------- the API's runner


RUN_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,100}$")


class DaggerRunRequest(RequestModel):
    """``POST /v1/dagger/runs``: the ``reflectvlm dagger`` options; the run goes to
    ``<runs_dir>/dagger/<name>``, and posting the same body again resumes it."""

    name: str = Field(pattern=RUN_NAME.pattern, description="the run's name (its directory)")
    iterations: int = Field(1, ge=1, le=100)
    trajectories: int = Field(100, ge=1, le=100_000)
    workers: int = Field(1, ge=0, le=64, description="local worker processes (0: external workers)")
    p: float = Field(0.5, ge=0, le=1, description="probability of executing the learner's action")
    horizon: int = Field(5, ge=1, le=50)
    init: str = Field("models/vlm-default", description="checkpoint of iteration 1's policy (relative: repo root)")
    data: list[str] = Field(default_factory=list, description="expert data directories (relative: repo root)")
    tasks: str = Field("seeds:0-899", description="task set of the rollouts (seeds below 900)")
    init_seeds: int = Field(5, ge=1, le=1000, description="init seeds 0..N-1 a rollout picks from")
    max_steps: int = Field(50, ge=1, le=500)
    image_size: int = Field(224, ge=16, le=1024)
    reflect_data: bool = Field(True, description="false: train without the reflect examples")
    lora: bool = False
    epochs: float = Field(1.0, gt=0)
    lr: float = Field(1e-4, gt=0)
    tower_lr: float | None = Field(None, gt=0, description="the vision tower's own learning rate (default: lr)")
    readout_weight: float = Field(0.0, ge=0, description="weight of the colour-list read-out's auxiliary loss")
    batch_size: int = Field(16, ge=1)
    expert_examples: int = Field(0, ge=0, description="expert examples drawn into each round's training set (0: all)")
    eval_tasks: int = Field(10, ge=0, le=100)
    eval_seeds: int = Field(1, ge=1, le=5)
    eval_modes: list[str] | None = None
    eval_max_steps: int = Field(50, ge=1, le=500)
    vlm_url: str | None = Field(None, description="a vlm_server to reload after each iteration")
    sim_urls: list[str] = Field(default_factory=list)
    dynamics_url: str | None = Field(None, description="a dynamics_server for the reflect-diffusion evaluation")
    dynamics_checkpoint: str | None = Field(
        None, description="else this dynamics checkpoint in process (relative: repo root; default: the shipped one)")


class DaggerEvalRequest(RequestModel):
    """``POST /v1/dagger/runs/{run_id}/evaluations``: the ``reflectvlm dagger-eval``
    options; episodes already in an iteration's evaluation are not run again."""

    iterations: list[int] | None = Field(None, description="iterations to evaluate (0: the run's --init policy); "
                                                            "default: the run's last")
    modes: list[str] = Field(min_length=1, description="test modes, e.g. [\"reflect-diffusion\"]")
    tasks: int = Field(100, ge=1, le=100, description="the first N tasks of eval100")
    seeds: int = Field(1, ge=1, le=5)
    max_steps: int = Field(50, ge=1, le=500)
    concurrency: int = Field(1, ge=1, le=64, description="episodes at a time")
    vlm_url: str | None = None
    sim_urls: list[str] = Field(default_factory=list)
    dynamics_urls: list[str] = Field(default_factory=list, description="dynamics servers for reflect-diffusion")
    dynamics_checkpoint: str | None = Field(None, description="else this dynamics checkpoint in process")


class DaggerRunner:
    """The orchestrator's side of ``POST /v1/dagger/runs``: each run is a
    ``reflectvlm dagger`` child process (so training never runs inside the API), in
    its own session (it goes on when the API stops), its log in ``<run>/dagger.log``;
    ``GET`` reads the run's ``state.json``."""

    def __init__(self, runs_dir: Path, repo_root: Path | None = None, extra_env: dict[str, str] | None = None):
        from services.common.settings import REPO_ROOT

        self.runs_dir = Path(runs_dir)
        self.repo_root = Path(repo_root or REPO_ROOT)
        self.extra_env = dict(extra_env or {})
        self._procs: dict[str, Any] = {}

    def _path(self, value: str) -> str:
        path = Path(value).expanduser()
        return str(path if path.is_absolute() else self.repo_root / path)

    def run_dir(self, name: str) -> Path:
        return self.runs_dir / name

    def submit(self, req: Any) -> dict:
        from services.common.http import ClientError

        if self._alive(req.name):
            raise ClientError(409, f"DAgger run {req.name!r} is running; poll GET /v1/dagger/runs/{req.name}")
        try:
            config = DaggerConfig(
                out_dir=str(self.run_dir(req.name)), iterations=req.iterations, trajectories=req.trajectories,
                workers=req.workers, p=req.p, horizon=req.horizon, init=self._path(req.init),
                data=tuple(self._path(d) for d in req.data), tasks=req.tasks, init_seeds=req.init_seeds,
                max_steps=req.max_steps, image_size=req.image_size, eval_max_steps=req.eval_max_steps,
                reflect_data=req.reflect_data, lora=req.lora, epochs=req.epochs, lr=req.lr,
                tower_lr=req.tower_lr, readout_weight=req.readout_weight,
                batch_size=req.batch_size, expert_examples=req.expert_examples, eval_tasks=req.eval_tasks,
                eval_seeds=req.eval_seeds,
                eval_modes=tuple(req.eval_modes) if req.eval_modes else None, vlm_url=req.vlm_url,
                sim_urls=tuple(req.sim_urls), dynamics_url=req.dynamics_url,
                dynamics_checkpoint=self._path(req.dynamics_checkpoint) if req.dynamics_checkpoint else None)
        except ValueError as exc:
            raise ClientError(422, str(exc)) from exc
        state_file = Path(config.out_dir) / STATE_FILE
        if state_file.exists():
            old = json.loads(state_file.read_text())
            if old.get("fingerprint") != config.fingerprint():
                raise ClientError(409, f"run {req.name!r} exists with other settings ({old.get('command')}); "
                                       "resume it with the same body or choose another name")
        from .processes import spawn_process

        argv = shlex.split(config.command())[1:]  # drop "reflectvlm"
        cmd = [sys.executable, "-m", "orchestrator.cli", *argv, "--quiet"]
        Path(config.out_dir).mkdir(parents=True, exist_ok=True)
        proc = spawn_process(f"dagger-{req.name}", cmd, "", Path(config.out_dir) / "dagger.log",
                             dict(os.environ, **self.extra_env), new_session=True)
        self._procs[req.name] = proc
        return {"run_id": req.name, "status": "running", "run_dir": config.out_dir, "pid": proc.process.pid,
                "command": config.command()}

    def add_evaluation(self, name: str, req: Any) -> dict | None:
        """Start ``reflectvlm dagger-eval`` on a stopped run (None: no such run)."""
        from services.common.http import ClientError

        if not RUN_NAME.match(name):
            return None
        run_dir = self.run_dir(name)
        try:
            state = read_run_state(run_dir)
        except DaggerError:  # no such run
            return None
        if self._alive(name) or _loop_running(state):
            raise ClientError(409, f"DAgger run {name!r} is running; add evaluations once it has stopped")
        if self._alive(f"{name}/eval"):
            raise ClientError(409, f"an evaluation of DAgger run {name!r} is running; poll GET /v1/dagger/runs/{name}")
        iterations = iterations_to_evaluate(state, req.iterations)
        try:
            EvalSpec(modes=tuple(req.modes), tasks=req.tasks, seeds=req.seeds, max_steps=req.max_steps,
                     dynamics_checkpoint=self._path(req.dynamics_checkpoint) if req.dynamics_checkpoint else None)
            for k in iterations:
                evaluation_target(state, run_dir, k)
        except (ValueError, DaggerError) as exc:
            raise ClientError(422, str(exc)) from exc
        argv = ["dagger-eval", str(run_dir), "--modes", ",".join(req.modes), "--tasks", str(req.tasks),
                "--seeds", str(req.seeds), "--max-steps", str(req.max_steps), "--concurrency", str(req.concurrency),
                "--quiet"]
        for k in iterations:
            argv += ["--iteration", str(k)]
        for flag, values in (("--sim-url", req.sim_urls), ("--dynamics-url", req.dynamics_urls),
                             ("--vlm-url", [req.vlm_url] if req.vlm_url else []),
                             ("--dynamics-checkpoint",
                              [self._path(req.dynamics_checkpoint)] if req.dynamics_checkpoint else [])):
            for value in values:
                argv += [flag, value]
        from .processes import spawn_process

        proc = spawn_process(f"dagger-eval-{name}", [sys.executable, "-m", "orchestrator.cli", *argv], "",
                             run_dir / EVAL_LOG, dict(os.environ, **self.extra_env), new_session=True)
        self._procs[f"{name}/eval"] = proc
        return {"run_id": name, "status": "evaluating", "iterations": iterations, "pid": proc.process.pid,
                "command": shlex.join(["reflectvlm", *argv])}

    def _evaluation(self, name: str) -> dict | None:
        """The last evaluation this API started on the run: running, or how it exited."""
        from .processes import log_tail

        proc = self._procs.get(f"{name}/eval")
        if proc is None:
            return None
        if proc.alive:
            return {"status": "running"}
        code = proc.process.returncode
        return {"status": "completed" if code == 0 else "failed", "returncode": code,
                "log_tail": None if code == 0 else log_tail(proc.log_path, 30)}

    def _alive(self, name: str) -> bool:
        proc = self._procs.get(name)
        return proc is not None and proc.alive

    def get(self, name: str) -> dict | None:
        from .processes import log_tail

        if not RUN_NAME.match(name):
            return None
        run_dir = self.run_dir(name)
        state_file = run_dir / STATE_FILE
        proc = self._procs.get(name)
        if not state_file.exists():
            if proc is None:
                return None
            status = "starting" if proc.alive else "failed"
            return {"run_id": name, "status": status, "run_dir": str(run_dir),
                    "log_tail": log_tail(proc.log_path, 30)}
        state = json.loads(state_file.read_text())
        status = state.get("status", "running")
        if status == "running" and not self._alive(name) and not _pid_alive(state):
            status = "interrupted"  # POST the same body again to resume
        iterations = {k: {"phases": sorted(v["phases"], key=PHASES.index)} for k, v in state["iterations"].items()}
        table_file = run_dir / TABLE_FILE
        return {"run_id": name, "status": status, "error": state.get("error"), "run_dir": str(run_dir),
                "command": state.get("command"), "iterations": iterations,
                "iterations_total": state["config"]["iterations"], "updated_at": state.get("updated_at"),
                "table": table_file.read_text() if table_file.exists() else None,
                "evaluation": self._evaluation(name),
                "log_tail": log_tail(run_dir / "dagger.log", 30) if status in ("failed", "interrupted") else None}


def _loop_running(state: dict) -> bool:
    """Whether the DAgger loop of this state is running now (on this host)."""
    return state.get("status") == "running" and _pid_alive(state)


def _pid_alive(state: dict) -> bool:
    if state.get("host") != socket.gethostname() or not state.get("pid"):
        return False
    try:
        os.kill(int(state["pid"]), 0)
    except (OSError, ValueError):
        return False
    return True


__all__ = [
    "DaggerConfig",
    "DaggerError",
    "DaggerEvalRequest",
    "DaggerHooks",
    "DaggerInterrupted",
    "DaggerRunRequest",
    "DaggerRunner",
    "DaggerState",
    "PHASES",
    "VARIANTS",
    "EvalSpec",
    "add_evaluation",
    "read_run_state",
    "load_run",
    "policy_checkpoint",
    "reload_vlm",
    "run_dagger",
    "sample_jobs",
    "variant_name",
    "variant_table",
]
