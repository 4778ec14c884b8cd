"""A DAgger run's ``state.json``: its config and, per iteration, each finished phase with
what it produced, rewritten atomically after every change; the lock evaluations hold
while they change it, and whether the loop that writes it is running."""

from __future__ import annotations

import fcntl
import json
import os
import socket
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from ..data.files import write_json
from .config import DaggerConfig

PHASES = ("enqueue", "rollouts", "aggregate", "train", "reload", "evaluate")
STATE_FILE = "state.json"
STATE_LOCK_FILE = ".state.lock"
STATE_VERSION = 1


class DaggerError(RuntimeError):
    """The loop cannot go on (the message says why and what to do)."""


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
                resumable = config.resumable_changes()
                changed = sorted(k for k, v in now.items() if k not in resumable and before.get(k) != v)
                raise DaggerError(f"{config.out_dir} holds a DAgger run with other settings (changed: "
                                  f"{', '.join(changed) or 'format'}); rerun it with its own settings "
                                  f"({data.get('command', '?')}) or choose another --out")
            data["config"] = config.to_json()  # resumable fields may have changed
        else:
            data = {"version": STATE_VERSION, "run": config.name, "run_key": config.run_key,
                    "fingerprint": config.fingerprint(), "config": config.to_json(), "iterations": {},
                    "created_at": timestamp()}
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
        self.iteration(k)["phases"][phase] = {"at": timestamp(), **info}
        self.save()

    def save(self) -> None:
        self.data["updated_at"] = timestamp()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        write_json(self.path, self.data)


def timestamp() -> float:
    return round(time.time(), 3)


def read_run_state(run_dir: Path) -> dict:
    """A DAgger run directory's ``state.json``, or a DaggerError saying it is none."""
    path = Path(run_dir) / STATE_FILE
    if not path.exists():
        raise DaggerError(f"{run_dir} holds no {STATE_FILE}: not a DAgger run directory")
    return json.loads(path.read_text())


@contextmanager
def state_lock(run_dir: Path) -> Iterator[None]:
    """Held while an evaluation reads, changes and writes the run's state, so that two
    ``dagger-eval`` processes on one run (say, two iterations at once) keep both records."""
    with open(Path(run_dir) / STATE_LOCK_FILE, "a") as handle:
        fcntl.flock(handle, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)


def loop_running(state: dict) -> bool:
    """Whether the DAgger loop of this state is running now (on this host)."""
    return state.get("status") == "running" and pid_alive(state)


def pid_alive(state: dict) -> bool:
    """Whether the process the state names (on this host) is alive."""
    if state.get("host") != socket.gethostname() or not state.get("pid"):
        return False
    try:
        os.kill(int(state["pid"]), 0)
    except (OSError, ValueError):
        return False
    return True


__all__ = ["PHASES", "STATE_FILE", "DaggerError", "DaggerState", "loop_running", "pid_alive", "read_run_state",
           "state_lock", "timestamp"]
