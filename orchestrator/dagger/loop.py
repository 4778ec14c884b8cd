"""DAgger post-training with reflection (paper section 4.1, Algorithm 1; Table 1).

``reflectvlm dagger --iterations K --trajectories N --out runs/dagger/NAME`` runs K
iterations; each has six phases, recorded in ``NAME/state.json`` as they finish, so
a crash at any point resumes where it stopped when the same command runs again:

1. ``enqueue``: N rollout jobs (distinct training boards with seeds below
   ``held_out_from``, a seeded init seed each) go to the Redis queue
   (:mod:`orchestrator.dagger.jobs`), each with the iteration's policy (``--init`` for the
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
tested with reflect-sim); the run writes ``summary.json`` and ``table.md``
(:mod:`orchestrator.dagger.report`, which also puts several runs into one table:
``reflectvlm dagger-table``). :mod:`orchestrator.dagger.evaluation` evaluates finished
iterations again (``reflectvlm dagger-eval``: more modes, tasks or seeds; iteration 0
is ``--init``); :mod:`orchestrator.dagger.export` copies the checkpoints and
evaluations of a run, small enough to keep in git, into a directory that
``dagger-eval`` and ``dagger-table`` take (``reflectvlm dagger-export``). The options
are :class:`orchestrator.dagger.config.DaggerConfig`; ``state.json`` is
:mod:`orchestrator.dagger.state`.

A stop (``run_dagger(stop=...)``: the CLI's Ctrl-C or SIGTERM) ends the current phase
at its next safe point, unrecorded, and raises :class:`DaggerStopped` (``state.json``
says ``interrupted``): no phase starts; the rollouts phase enqueues nothing more and
stops its local workers (each finishes its running job, which RQ hands out again if
it cannot); training writes a resume point after its current step; the evaluation
lets its running episodes finish for ``stop_grace_s``. The same command resumes.

Run directory::

    NAME/state.json  summary.json  table.md  logs/worker-*.log
    NAME/expert_data/<i>/llava.json        (--no-reflect-data: propose-only copies of --data)
    NAME/iter_k/rollouts/t<task>_s<init>/  (one complete directory per job, see orchestrator.dagger.rollouts)
    NAME/iter_k/dataset/llava.json         (the iteration's samples)
    NAME/iter_k/checkpoint/                (save_pretrained + training_record.json, metrics.jsonl: the curves)
    NAME/iter_k/eval/                      (results.jsonl, summary.json, results.md)
    NAME/iter_k/summary.json
    NAME/iter_0/eval/  NAME/iter_0/summary.json   (dagger-eval --iteration 0: the --init policy)
"""

from __future__ import annotations

import json
import logging
import os
import random
import re
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from ..data.collect import KINDS, LLAVA_FILE
from ..processes import log_tail, spawn_process
from ..settings import WorkerSettings
from .config import DaggerConfig, EvalSpec
from .evaluation import evaluate_policy, serve_checkpoint
from .jobs import MISSING, TERMINAL_FAILURES, JobQueue, QueueUnavailable, RolloutJob
from .report import restored_differences, write_iteration_summary, write_run_summary
from .rollouts import aggregate, complete_jobs, filter_dataset, is_complete, job_path, remove_staging
from .state import PHASES, DaggerError, DaggerState

logger = logging.getLogger("reflectvlm.dagger")


class DaggerInterrupted(RuntimeError):
    """Raised by a test hook between phases (simulates a crash)."""


class DaggerStopped(RuntimeError):
    """The loop was asked to stop and did, at a safe point of ``phase`` of iteration
    ``iteration`` (the phase is not recorded as done; the same command resumes it)."""

    def __init__(self, iteration: int, phase: str, where: str) -> None:
        self.iteration, self.phase = iteration, phase
        super().__init__(f"stopped in iteration {iteration}, phase {phase}: {where}")


@dataclass
class DaggerHooks:
    """Test hooks: ``after_phase(iteration, phase)`` runs after each phase is recorded."""

    after_phase: Callable[[int, str], None] | None = None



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
                       image_size=config.image_size, model_version=model_version, seed=config.seed,
                       coin=config.coin_key or "")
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

    def stop(self, timeout: float = 15.0) -> None:
        """SIGTERM to every worker (RQ's warm shutdown: each finishes its running job),
        then each is killed that has not exited ``timeout`` seconds later."""
        for proc in self.procs:
            if proc.alive:
                proc.process.send_signal(signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self.procs:
            proc.stop(timeout=max(0.0, deadline - time.monotonic()))
        self.procs = []


# ------------------------------------------------------------------------- phases


class _Phases:
    def __init__(self, config: DaggerConfig, settings: WorkerSettings, state: DaggerState, hooks: DaggerHooks,
                 progress: bool, stop: threading.Event | None = None, stop_grace_s: float = 30.0):
        self.config = config
        self.settings = settings
        self.state = state
        self.hooks = hooks
        self.progress = progress
        self.queue = JobQueue(settings)
        self.stop = stop if stop is not None else threading.Event()
        self.stop_grace_s = stop_grace_s

    def run(self) -> dict:
        for k in range(1, self.config.iterations + 1):
            for phase in PHASES:
                if self.state.done(k, phase):
                    continue
                if self.stop.is_set():
                    raise DaggerStopped(k, phase, "before it started")
                logger.info("iteration %d: %s", k, phase)
                info = getattr(self, f"_{phase}")(k)
                self.state.mark(k, phase, **info)
                for difference in restored_differences(self.state, k) if phase == "aggregate" else ():
                    logger.warning("iteration %d, made again from its export, differs from it: %s", k, difference)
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
        answer = serve_checkpoint(self.config.vlm_url, checkpoint, version, token=self.settings.service_token())
        if answer["reloaded"]:
            logger.info("the VLM server at %s now serves %s", self.config.vlm_url, answer["model_version"])
        return answer

    def _enqueue(self, k: int) -> dict:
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
        cut = complete = False
        try:
            while not self.stop.is_set():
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
                    complete = True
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
                self.stop.wait(self.config.poll_s)
        except KeyboardInterrupt:  # a second signal: the local workers' running jobs are cut (RQ retries them)
            cut = True
            raise
        finally:
            bar.close()
            if workers is not None:
                workers.stop(timeout=1.0 if cut else 15.0)
        if not complete:  # stopped
            done = complete_jobs(out_dir, names.values())
            raise DaggerStopped(k, "rollouts", f"{len(done)} of {len(jobs)} jobs complete, the rest stay in queue "
                                f"{self.settings.queue} (the local workers finished their running jobs)")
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
        from services.common.resume import TrainingStopped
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
            try:
                train(config, progress=self.progress, stop=self.stop, report_to=c.report_to)
            except TrainingStopped as stopped:
                raise DaggerStopped(k, "train", f"at step {stopped.step} of {stopped.total}, resume point in "
                                    f"{stopped.resume}") from None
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
        answer = serve_checkpoint(self.config.vlm_url, Path(train_info["checkpoint"]), train_info["model_version"],
                                  token=self.settings.service_token())
        return {"vlm_url": self.config.vlm_url, **answer}

    # 6 ---------------------------------------------------------------------------

    def _evaluate(self, k: int) -> dict:
        if not self.config.eval_tasks:
            return {"skipped": "--eval-tasks 0"}
        train_info = self.state.info(k, "train")
        kept = evaluate_policy(Path(train_info["checkpoint"]), train_info["model_version"],
                               EvalSpec.of_config(self.config), iteration_dir(self.config, k) / "eval",
                               self.settings, self.progress, stop=self.stop, stop_grace_s=self.stop_grace_s)
        if kept.pop("stopped"):
            raise DaggerStopped(k, "evaluate", f"{kept.pop('episodes_unrun')} episode(s) not run; the finished ones "
                                f"are in {kept['eval_dir']}")
        kept.pop("episodes_unrun")
        return kept

    # summaries -------------------------------------------------------------------

    def _write_iteration_summary(self, k: int) -> dict:
        return write_iteration_summary(self.state, k)

    def _write_run_summary(self) -> dict:
        return write_run_summary(self.state)


def run_dagger(config: DaggerConfig, settings: WorkerSettings, hooks: DaggerHooks | None = None,
               progress: bool = True, stop: threading.Event | None = None, stop_grace_s: float = 30.0) -> dict:
    """Run (or resume) the DAgger loop; returns the run summary (also ``summary.json``).
    Once ``stop`` is set the current phase ends at its next safe point and
    :class:`DaggerStopped` is raised (``state.json``: ``interrupted``)."""
    Path(config.out_dir).mkdir(parents=True, exist_ok=True)
    state = DaggerState.open(config)
    try:
        summary = _Phases(config, settings, state, hooks or DaggerHooks(), progress, stop, stop_grace_s).run()
    except DaggerStopped as exc:
        state.data.update(status="interrupted", error=str(exc))
        state.save()
        raise
    except BaseException as exc:
        state.data.update(status="failed" if isinstance(exc, Exception) else "interrupted",
                          error=f"{type(exc).__name__}: {exc}")
        state.save()
        raise
    state.data.update(status="completed", error=None)
    state.save()
    return summary


__all__ = ["DaggerHooks", "DaggerInterrupted", "DaggerStopped", "LocalWorkers", "policy_checkpoint", "run_dagger",
           "sample_jobs"]
