"""Evaluating DAgger checkpoints: :func:`evaluate_policy` runs
:func:`orchestrator.evaluate.evaluate` on one checkpoint (the loop's ``evaluate`` phase),
:func:`add_evaluation` evaluates finished iterations of a stopped run again with more
modes, tasks or seeds (``reflectvlm dagger-eval``) and rewrites its summaries."""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

from services.sim_worker.assembly.tasksets import EVAL_INIT_SEEDS, eval_task_seeds

from ..clients import ServiceError, reload_vlm
from ..evaluate import SUMMARY, TABLE, evaluate, load_results, markdown_table, summarize
from ..planners import PLANNERS, create_planner
from ..planners.vlm import DEFAULT_HORIZON
from ..roles import Roles, RoleSources
from ..settings import WorkerSettings
from .config import EvalSpec
from .report import write_iteration_summary, write_run_summary
from .state import (
    PHASES,
    STATE_FILE,
    DaggerError,
    DaggerState,
    loop_running,
    read_run_state,
    state_lock,
    timestamp,
)

logger = logging.getLogger("reflectvlm.dagger")

# what an iteration's evaluation keeps per mode (the rest stays in its eval_dir)
MODE_FIELDS = ("success_rate", "success_std", "success_by_seed", "episodes", "completed", "failed", "steps_mean",
               "model_versions")


def evaluate_policy(checkpoint: Path, version: str, spec: EvalSpec, out_dir: Path, settings: WorkerSettings,
                    progress: bool = True, stop: threading.Event | None = None, stop_grace_s: float = 0.0) -> dict:
    """:func:`orchestrator.evaluate.evaluate` of one checkpoint into ``out_dir`` (episodes
    already there are not run again); the per-mode figures an iteration keeps, whether
    ``stop`` stopped it (``stopped``: no episode started after it was set, the running
    ones had ``stop_grace_s``) and how many episodes it left unrun."""
    calls = settings.client_options()  # the workers' timeout, retries and token
    if spec.vlm_url:
        serve_checkpoint(spec.vlm_url, checkpoint, version, token=calls["token"])
    roles = Roles(RoleSources(sim_urls=spec.sim_urls, vlm_urls=(spec.vlm_url,) if spec.vlm_url else (),
                              dynamics_urls=spec.dynamics_urls, checkpoint=str(checkpoint),
                              dynamics_checkpoint=spec.dynamics_checkpoint, torch_threads=spec.threads,
                              sim_cache_size=8, call_options=calls))
    try:
        needs = {"sim"}.union(*(PLANNERS[mode].needs for mode in spec.modes))
        roles.planner_roles(needs)  # load the models now: a bad checkpoint fails the phase, not each episode
        horizon = DEFAULT_HORIZON if spec.horizon is None else spec.horizon

        def make_planner(mode: str):
            return create_planner(mode, **roles.planner_roles(PLANNERS[mode].needs | {"sim"}), horizon=horizon,
                                  reflect_rounds=spec.reflect_rounds, seed=0)

        summary = evaluate(list(spec.modes), eval_task_seeds(spec.tasks), list(EVAL_INIT_SEEDS[: spec.seeds]),
                           make_planner, roles.sim, out_dir, concurrency=spec.concurrency, max_steps=spec.max_steps,
                           progress=progress, filmstrips=0, stop=stop, stop_grace_s=stop_grace_s)
    finally:
        roles.close()
    return {"modes": kept_modes(summary), "eval_dir": str(out_dir), "stopped": summary["stopped"],
            "episodes_unrun": summary["episodes_unrun"]}


def kept_modes(summary: dict) -> dict:
    """The ``MODE_FIELDS`` of each mode of an :func:`orchestrator.evaluate.evaluate` summary."""
    return {mode: {key: m[key] for key in MODE_FIELDS} for mode, m in summary["modes"].items()}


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


def iterations_to_evaluate(state: dict, iterations: Sequence[int] | None) -> list[int]:
    """The iterations asked for, else the run's last."""
    return [state["config"]["iterations"]] if iterations is None else list(iterations)


def add_evaluation(run_dir: Path, iterations: Sequence[int] | None, spec: EvalSpec, settings: WorkerSettings,
                   progress: bool = True, stop: threading.Event | None = None, stop_grace_s: float = 0.0) -> dict:
    """Evaluate finished iterations of a DAgger run again, with more modes, tasks or
    seeds (``reflectvlm dagger-eval``); iteration 0 is the run's ``--init`` policy (the
    paper's BC column), None the run's last. Episodes go to ``iter_k/eval`` beside the
    loop's (those already there are not run again); an iteration's evaluation becomes
    every episode in that directory, and its summary, the run's summary and
    ``table.md`` are rewritten. The planners look ``spec.horizon`` steps ahead, else
    the run's H. Once ``stop`` is set no episode starts (the running ones have
    ``stop_grace_s``), the episodes finished so far are recorded as the iteration's
    evaluation and no later iteration is evaluated; the run summary then says
    ``stopped`` (a rerun runs the rest). Returns the run summary."""
    state = DaggerState(Path(run_dir) / STATE_FILE, read_run_state(run_dir))
    if loop_running(state.data):
        raise DaggerError(f"the DAgger run in {run_dir} is running (pid {state.data['pid']}); add evaluations once "
                          "it has stopped, so that neither writes over the other's state")
    if spec.horizon is None:
        spec = replace(spec, horizon=state.data["config"]["horizon"])
    iterations = iterations_to_evaluate(state.data, iterations)
    targets = {k: evaluation_target(state.data, Path(run_dir), k) for k in iterations}  # all checked first
    for k, (checkpoint, version) in targets.items():
        if stop is not None and stop.is_set():  # before the log line: no evaluation is announced that never runs
            break
        out_dir = Path(run_dir) / f"iter_{k}" / "eval"
        logger.info("iteration %d: evaluating %s with %s on %d task(s)", k, checkpoint, ",".join(spec.modes),
                    spec.tasks)
        started = time.monotonic()
        evaluate_policy(checkpoint, version, spec, out_dir, settings, progress, stop, stop_grace_s)
        wall_s = round(time.monotonic() - started, 1)
        with state_lock(Path(run_dir)):  # another dagger-eval of the run may have recorded its own meanwhile
            state = DaggerState(state.path, read_run_state(run_dir))
            everything = summarize(list(load_results(out_dir).values()))  # the loop's episodes and these
            (out_dir / SUMMARY).write_text(json.dumps(everything, indent=2) + "\n")
            (out_dir / TABLE).write_text(markdown_table(everything) + "\n")
            record = state.phases(k).get("evaluate", {})
            added = record.get("added", []) + [{"at": timestamp(), **spec.record(), "wall_s": wall_s}]
            state.mark(k, "evaluate", modes=kept_modes(everything), eval_dir=str(out_dir), added=added)
            write_iteration_summary(state, k)
    with state_lock(Path(run_dir)):
        summary = write_run_summary(DaggerState(state.path, read_run_state(run_dir)))
    return {**summary, "stopped": bool(stop is not None and stop.is_set())}


def serve_checkpoint(vlm_url: str, checkpoint: Path, version: str | None, token: str | None) -> dict:
    """:func:`orchestrator.clients.reload_vlm`, a failure of which stops the loop or the
    evaluation with its message (a DaggerError)."""
    try:
        return reload_vlm(vlm_url, checkpoint, version, token=token)
    except ServiceError as exc:
        raise DaggerError(str(exc)) from exc


__all__ = ["MODE_FIELDS", "add_evaluation", "evaluate_policy", "evaluation_target", "iterations_to_evaluate",
           "kept_modes", "serve_checkpoint"]
