"""The API's side of DAgger: the request bodies of ``POST /v1/dagger/runs`` and ``POST
/v1/dagger/runs/{id}/evaluations`` (derived from the option tables of
:mod:`orchestrator.dagger.config`: every ``reflectvlm dagger`` / ``dagger-eval`` option
that makes sense over HTTP) and :class:`DaggerRunner`, which starts each run and each
evaluation as a ``reflectvlm`` process and reads their state."""

from __future__ import annotations

import json
import os
import re
import shlex
import sys
from pathlib import Path
from typing import Any

from pydantic import Field, create_model

from services.common.http import ClientError
from services.common.schemas import RequestModel
from services.common.settings import REPO_ROOT

from ..processes import log_tail, spawn_process
from .config import DaggerConfig, EvalSpec
from .evaluation import evaluation_target, iterations_to_evaluate
from .report import TABLE_FILE
from .state import PHASES, STATE_FILE, DaggerError, loop_running, pid_alive, read_run_state

RUN_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,100}$")
EVAL_LOG = "dagger-eval.log"  # the log of an evaluation the API started

DaggerRunRequest = create_model(
    "DaggerRunRequest",
    __base__=RequestModel,
    __module__=__name__,
    __doc__="``POST /v1/dagger/runs``: the ``reflectvlm dagger`` options; the run goes to "
            "``<runs_dir>/dagger/<name>``, and posting the same body again resumes it.",
    name=(str, Field(pattern=RUN_NAME.pattern, description="the run's name (its directory)")),
    **DaggerConfig.request_fields(),
)

DaggerEvalRequest = create_model(
    "DaggerEvalRequest",
    __base__=RequestModel,
    __module__=__name__,
    __doc__="``POST /v1/dagger/runs/{run_id}/evaluations``: the ``reflectvlm dagger-eval`` options; episodes "
            "already in an iteration's evaluation are not run again.",
    iterations=(list[int] | None, Field(None, description="iterations to evaluate (0: the run's --init policy); "
                                                          "default: the run's last")),
    **EvalSpec.request_fields(),
)


class DaggerRunner:
    """The orchestrator's side of ``POST /v1/dagger/runs``: each run is a
    ``reflectvlm dagger`` child process (so training never runs inside the API), in
    its own session (it goes on when the API stops), its log in ``<run>/dagger.log``;
    ``GET`` reads the run's ``state.json``."""

    def __init__(self, runs_dir: Path, repo_root: Path | None = None, extra_env: dict[str, str] | None = None):
        self.runs_dir = Path(runs_dir)
        self.repo_root = Path(repo_root or REPO_ROOT)
        self.extra_env = dict(extra_env or {})
        self._procs: dict[str, Any] = {}

    def _path(self, value: str) -> str:
        path = Path(value).expanduser()
        return str(path if path.is_absolute() else self.repo_root / path)

    def run_dir(self, name: str) -> Path:
        return self.runs_dir / name

    def config(self, req: Any) -> DaggerConfig:
        """The run a request asks for: its options, paths relative to the repository
        root, the run directory from its name (a ValueError when an option is wrong)."""
        return DaggerConfig.from_request(req, self._path, out_dir=str(self.run_dir(req.name)))

    def submit(self, req: Any) -> dict:
        if self._alive(req.name):
            raise ClientError(409, f"DAgger run {req.name!r} is running; poll GET /v1/dagger/runs/{req.name}")
        try:
            config = self.config(req)
        except ValueError as exc:
            raise ClientError(422, str(exc)) from exc
        state_file = Path(config.out_dir) / STATE_FILE
        if state_file.exists():
            old = json.loads(state_file.read_text())
            if old.get("fingerprint") != config.fingerprint():
                raise ClientError(409, f"run {req.name!r} exists with other settings ({old.get('command')}); "
                                       "resume it with the same body or choose another name")
        cmd = [sys.executable, "-m", "orchestrator.cli", "dagger", *config.to_argv(), "--quiet"]
        Path(config.out_dir).mkdir(parents=True, exist_ok=True)
        proc = spawn_process(f"dagger-{req.name}", cmd, "", Path(config.out_dir) / "dagger.log",
                             dict(os.environ, **self.extra_env), new_session=True)
        self._procs[req.name] = proc
        return {"run_id": req.name, "status": "running", "run_dir": config.out_dir, "pid": proc.process.pid,
                "command": config.command()}

    def add_evaluation(self, name: str, req: Any) -> dict | None:
        """Start ``reflectvlm dagger-eval`` on a stopped run (None: no such run)."""
        if not RUN_NAME.match(name):
            return None
        run_dir = self.run_dir(name)
        try:
            state = read_run_state(run_dir)
        except DaggerError:  # no such run
            return None
        if self._alive(name) or loop_running(state):
            raise ClientError(409, f"DAgger run {name!r} is running; add evaluations once it has stopped")
        if self._alive(f"{name}/eval"):
            raise ClientError(409, f"an evaluation of DAgger run {name!r} is running; poll GET /v1/dagger/runs/{name}")
        iterations = iterations_to_evaluate(state, req.iterations)
        try:
            spec = EvalSpec.from_request(req, self._path)
            for k in iterations:
                evaluation_target(state, run_dir, k)
        except (ValueError, DaggerError) as exc:
            raise ClientError(422, str(exc)) from exc
        argv = ["dagger-eval", str(run_dir), *spec.to_argv(), "--quiet"]
        for k in iterations:
            argv += ["--iteration", str(k)]
        proc = spawn_process(f"dagger-eval-{name}", [sys.executable, "-m", "orchestrator.cli", *argv], "",
                             run_dir / EVAL_LOG, dict(os.environ, **self.extra_env), new_session=True)
        self._procs[f"{name}/eval"] = proc
        return {"run_id": name, "status": "evaluating", "iterations": iterations, "pid": proc.process.pid,
                "command": shlex.join(["reflectvlm", *argv])}

    def _evaluation(self, name: str) -> dict | None:
        """The last evaluation this API started on the run: running, or how it exited."""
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
        if status == "running" and not self._alive(name) and not pid_alive(state):
            status = "interrupted"  # POST the same body again to resume
        iterations = {k: {"phases": sorted(v["phases"], key=PHASES.index)} for k, v in state["iterations"].items()}
        table_file = run_dir / TABLE_FILE
        return {"run_id": name, "status": status, "error": state.get("error"), "run_dir": str(run_dir),
                "command": state.get("command"), "iterations": iterations,
                "iterations_total": state["config"]["iterations"], "updated_at": state.get("updated_at"),
                "table": table_file.read_text() if table_file.exists() else None,
                "evaluation": self._evaluation(name),
                "log_tail": log_tail(run_dir / "dagger.log", 30) if status in ("failed", "interrupted") else None}


__all__ = ["RUN_NAME", "DaggerEvalRequest", "DaggerRunRequest", "DaggerRunner"]
