"""Where the episode viewer finds what it shows: evaluations, their episodes, and each
episode's frames. Two catalogs meet one Protocol: :class:`DirectoryCatalog` reads run
directories on disk (``reflectvlm eval --out DIR``; ``reflectvlm view DIR``), and
:class:`StoreCatalog` reads the orchestrator's records in Redis (evaluations started
through the API, whose episodes live in their run directories, and episodes started
with ``POST /v1/episodes``, whose steps and frames live in Redis).

An evaluation's episodes are keyed ``<mode>_<task seed>_<init seed>`` (the frames
directory of a run is ``frames/<mode>/<task>_<init>``); the API's own episodes are
the pseudo-evaluation :data:`API_EPISODES`, keyed by episode id. Pure reading: nothing
here writes.
"""

from __future__ import annotations

import json
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from services.common.actions import DONE

from ..episode import MAX_STEPS
from ..evaluate import (
    FILMSTRIPS,
    FRAMES,
    RESULTS,
    RUN_PLAN,
    SUMMARY,
    EpisodeKey,
    filmstrip_path,
    frames_dir,
    summarize,
)

API_EPISODES = "api-episodes"  # the pseudo-evaluation of the episodes started with POST /v1/episodes
LIVE_WINDOW_S = 120.0  # a run directory without a plan counts as running while results.jsonl changed this recently
FRAME_NAME_CHARS = set("abcdefghijklmnopqrstuvwxyz0123456789_")


class NotARunDirectory(ValueError):
    """``reflectvlm view`` was given a directory that holds no evaluation."""


@dataclass
class EvaluationView:
    """One evaluation as the list page shows it."""

    id: str
    state: str  # running, completed, failed, interrupted, stopped
    modes: list[str]
    tasks: str
    seeds: int  # init seeds (seed runs)
    episodes_done: int
    episodes_total: int | None
    success: dict[str, float] = field(default_factory=dict)  # % by mode
    time_per_step_s: dict[str, float] = field(default_factory=dict)  # by mode
    model_versions: list[str] = field(default_factory=list)
    created_at: float | None = None
    reason: str | None = None
    source: str = "run directory"

    def to_json(self) -> dict:
        return dict(self.__dict__)


def episode_key(row: dict) -> str:
    key = EpisodeKey.of(row)
    return f"{key.mode}_{key.task_seed}_{key.init_seed}"


def parse_episode_key(key: str) -> EpisodeKey | None:
    """``reflect-sim_1000005_0`` -> its key, or ``None`` for anything else."""
    parts = key.rsplit("_", 2)
    if len(parts) != 3 or not parts[0] or not parts[1].isdigit() or not parts[2].isdigit():
        return None
    return EpisodeKey(parts[0], int(parts[1]), int(parts[2]))


def valid_frame_name(name: str) -> bool:
    """A frame name as episodes write them (``goal``, ``obs_003``, ``future_002``): no
    path can be made of one."""
    return bool(name) and set(name) <= FRAME_NAME_CHARS


def failure_cause(row: dict, max_steps: int = MAX_STEPS) -> str | None:
    """Why an episode did not succeed, in a few words; ``None`` for a success."""
    if row.get("status") == "running":
        return None
    if row.get("status") not in (None, "completed"):
        return f"{row.get('status')}: {row.get('reason') or 'no reason given'}"
    if row.get("success"):
        return None
    steps = row.get("steps") or []
    if steps and steps[-1].get("action") == DONE:
        return "said done before the goal"
    if len(steps) >= max_steps:
        return "step limit"
    return "stopped short"


def outcome(row: dict) -> str:
    if row.get("status") == "running":
        return "running"
    return "success" if row.get("success") else "failure"


def episode_row(row: dict, key: str | None = None) -> dict:
    """The line of the episodes table for one record."""
    steps = row.get("steps") or []
    return {
        "key": key or episode_key(row),
        "mode": row.get("mode"),
        "task": (row.get("task") or {}).get("seed"),
        "init_seed": row.get("init_seed"),
        "outcome": outcome(row),
        "steps": len(steps),
        "pieces": row.get("num_pieces"),
        "cause": failure_cause(row) or "",
        "wall_s": round(float(row.get("wall_s") or 0.0), 2),
    }


class Catalog(Protocol):
    """What the viewer reads; met by :class:`DirectoryCatalog` and :class:`StoreCatalog`."""

    def evaluations(self) -> list[EvaluationView]: ...

    def evaluation(self, evaluation_id: str) -> EvaluationView | None: ...

    def episodes(self, evaluation_id: str) -> list[dict] | None:
        """The evaluation's episode records in run order; ``None`` for an unknown id."""

    def episode(self, evaluation_id: str, key: str) -> dict | None: ...

    def frame(self, evaluation_id: str, key: str, name: str) -> bytes | None:
        """A frame's PNG bytes (``goal``, ``obs_000``, ``future_000`` ...), if kept."""

    def media(self, evaluation_id: str, key: str, suffix: str) -> Path | None:
        """The episode's filmstrip (``png``) or video (``mp4``) file, if one was made."""


class ResultsFile:
    """A results.jsonl read once and then only its new lines (a live evaluation appends
    to it; a rerun may append a newer line for an episode: the last one counts). A
    torn last line is left for the next read."""

    def __init__(self, path: Path):
        self.path = path
        self._lock = threading.Lock()
        self._identity: tuple[int, int] | None = None
        self._offset = 0
        self._rows: dict[EpisodeKey, dict] = {}
        self.mtime = 0.0

    def rows(self) -> dict[EpisodeKey, dict]:
        with self._lock:
            try:
                stat = self.path.stat()
            except FileNotFoundError:
                self._identity, self._offset, self._rows = None, 0, {}
                return {}
            identity = (stat.st_dev, stat.st_ino)
            if identity != self._identity or stat.st_size < self._offset:  # replaced or cut: read it all again
                self._identity, self._offset, self._rows = identity, 0, {}
            self.mtime = stat.st_mtime
            if stat.st_size > self._offset:
                with open(self.path, "rb") as f:
                    f.seek(self._offset)
                    chunk = f.read(stat.st_size - self._offset)
                whole = chunk.rfind(b"\n") + 1  # up to the last complete line
                for line in chunk[:whole].splitlines():
                    try:
                        row = json.loads(line)
                        self._rows[EpisodeKey.of(row)] = row
                    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                        continue  # not a result line: skipped, as load_results does
                self._offset += whole
            return self._rows

    @property
    def version(self) -> tuple:
        """Changes whenever what :meth:`rows` read changes (the file replaced or grown)."""
        return self._identity, self._offset


def mode_figures(summary: dict) -> dict:
    """The list page's figures of a :func:`summarize` result: success and seconds per
    step by mode, and the model versions."""
    modes = summary["modes"]
    return {"success": {m: round(s["success_rate"], 1) for m, s in modes.items()},
            "time_per_step_s": {m: round(sum(s["time_per_step_s"].values()), 3) for m, s in modes.items()},
            "model_versions": sorted({v for s in modes.values() for v in s["model_versions"]})}


class RunDirectory:
    """One evaluation's run directory: results.jsonl, summary.json, run.json (its plan),
    frames/ and filmstrips/."""

    def __init__(self, path: Path, ident: str):
        self.path = path
        self.id = ident
        self.results = ResultsFile(path / RESULTS)
        self._summary: tuple[tuple, dict] | None = None  # (what the results file was, its summary)

    def summary(self, rows: list[dict]) -> dict:
        """summarize() of the rows, computed again only once results.jsonl changed."""
        seen = (self.results.version, len(rows))
        if self._summary is None or self._summary[0] != seen:
            self._summary = (seen, summarize(rows) if rows else {"modes": {}})
        return self._summary[1]

    def _json(self, name: str) -> dict:
        try:
            return json.loads((self.path / name).read_text())
        except (FileNotFoundError, json.JSONDecodeError):
            return {}

    def records(self) -> list[dict]:
        return list(self.results.rows().values())

    def view(self, state: str | None = None, extra: dict | None = None) -> EvaluationView:
        """The list line of this run. ``state`` (from a store's record) wins over what
        the directory says."""
        plan, rows = self._json(RUN_PLAN), self.records()
        summary = self.summary(rows)
        modes = plan.get("modes") or sorted(summary["modes"])
        done = sum(1 for r in rows if r.get("status") == "completed")
        total = plan.get("episodes_total")
        if state is None:
            state = self._state(plan)
        extra = extra or {}
        return EvaluationView(
            id=self.id,
            state=state,
            modes=list(modes),
            tasks=str(plan.get("tasks") or extra.get("tasks") or "-"),
            seeds=len(plan.get("init_seeds") or []) or len({r.get("init_seed") for r in rows}),
            episodes_done=done,
            episodes_total=total if total is not None else extra.get("episodes_total"),
            **mode_figures(summary),
            created_at=plan.get("started_at") or extra.get("created_at") or self._created(),
            reason=plan.get("reason") or extra.get("reason"),
            source=extra.get("source", "run directory"),
        )

    def _created(self) -> float | None:
        try:
            return (self.path / RESULTS).stat().st_mtime
        except FileNotFoundError:
            return None

    def _state(self, plan: dict) -> str:
        status = plan.get("status")
        if status == "running":
            pid, host = plan.get("pid"), plan.get("host")
            if pid and host == os.uname().nodename and not _alive(int(pid)):
                return "interrupted"  # its process is gone without writing how it ended
            return "running"
        if status:
            return status
        # an old run directory, without a plan: done once its summary covers every row
        if (self.path / SUMMARY).exists() and self._json(SUMMARY).get("stopped") is False:
            return "completed"
        if time.time() - self.results.mtime < LIVE_WINDOW_S:
            return "running"
        return "stopped"

    def frame(self, key: EpisodeKey, name: str) -> bytes | None:
        path = frames_dir(self.path, key.mode, key.task_seed, key.init_seed) / f"{name}.png"
        return path.read_bytes() if path.is_file() else None

    def media(self, key: EpisodeKey, suffix: str) -> Path | None:
        path = filmstrip_path(self.path, key.mode, key.task_seed, key.init_seed).with_suffix(f".{suffix}")
        return path if path.is_file() else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass  # alive, another user's
    return True


def find_run_directories(root: Path, depth: int = 3) -> list[Path]:
    """Run directories (holding results.jsonl or run.json) at or under ``root``, at most
    ``depth`` levels down, sorted."""
    found: list[Path] = []

    def walk(path: Path, left: int) -> None:
        if (path / RESULTS).is_file() or (path / RUN_PLAN).is_file():
            found.append(path)
            return
        if left == 0:
            return
        try:
            children = sorted(p for p in path.iterdir() if p.is_dir() and not p.name.startswith("."))
        except OSError:
            return
        for child in children:
            if child.name in (FRAMES, FILMSTRIPS, "logs"):
                continue
            walk(child, left - 1)

    walk(root, depth)
    return found


class RunsCatalog:
    """What both catalogs read the same way: an evaluation's episodes, frames and media
    from its run directory. A subclass says where an evaluation's directory is."""

    def _run(self, evaluation_id: str) -> RunDirectory | None:
        raise NotImplementedError

    def _located(self, evaluation_id: str, key: str) -> tuple[RunDirectory, EpisodeKey] | None:
        run, parsed = self._run(evaluation_id), parse_episode_key(key)
        return None if run is None or parsed is None else (run, parsed)

    def evaluation(self, evaluation_id: str) -> EvaluationView | None:
        run = self._run(evaluation_id)
        return run.view() if run else None

    def episodes(self, evaluation_id: str) -> list[dict] | None:
        run = self._run(evaluation_id)
        return run.records() if run else None

    def episode(self, evaluation_id: str, key: str) -> dict | None:
        found = self._located(evaluation_id, key)
        return found[0].results.rows().get(found[1]) if found else None

    def frame(self, evaluation_id: str, key: str, name: str) -> bytes | None:
        found = self._located(evaluation_id, key) if valid_frame_name(name) else None
        return found[0].frame(found[1], name) if found else None

    def media(self, evaluation_id: str, key: str, suffix: str) -> Path | None:
        found = self._located(evaluation_id, key)
        return found[0].media(found[1], suffix) if found else None


class DirectoryCatalog(RunsCatalog):
    """The evaluations in a run directory, or in every run directory under a folder
    (found again on each listing, so a run started later shows up)."""

    def __init__(self, root: Path):
        root = Path(root)
        if not root.is_dir():
            raise NotARunDirectory(f"{root} is not a directory: expected a run directory (reflectvlm eval --out DIR) "
                                   "or a folder holding run directories")
        if not find_run_directories(root):
            raise NotARunDirectory(f"{root} holds no evaluation: expected a run directory with {RESULTS} or "
                                   f"{RUN_PLAN} (reflectvlm eval --out DIR), or a folder with such directories "
                                   "at most 3 levels down")
        self.root = root
        self._runs: dict[str, RunDirectory] = {}
        self._lock = threading.Lock()

    def _ident(self, path: Path) -> str:
        if path == self.root:
            return path.resolve().name or "run"
        return "~".join(path.relative_to(self.root).parts)

    def _scan(self) -> dict[str, RunDirectory]:
        with self._lock:
            for path in find_run_directories(self.root):
                ident = self._ident(path)
                if ident not in self._runs:
                    self._runs[ident] = RunDirectory(path, ident)
            return dict(self._runs)

    def _run(self, evaluation_id: str) -> RunDirectory | None:
        run = self._runs.get(evaluation_id)
        return run if run is not None else self._scan().get(evaluation_id)

    def evaluations(self) -> list[EvaluationView]:
        views = [run.view() for run in self._scan().values()]
        return sorted(views, key=lambda v: -(v.created_at or 0.0))


class StoreCatalog(RunsCatalog):
    """The orchestrator's records: evaluations from Redis (each with its run directory
    on this replica's disk), and the episodes started with ``POST /v1/episodes`` as the
    pseudo-evaluation :data:`API_EPISODES`, their steps and frames in Redis."""

    def __init__(self, store):
        self.store = store
        self._runs: dict[str, RunDirectory] = {}

    def _run_of(self, doc: dict) -> RunDirectory:
        ident = doc["evaluation_id"]
        run = self._runs.get(ident)
        if run is None:
            run = self._runs[ident] = RunDirectory(Path(doc.get("run_dir") or "."), ident)
        return run

    def _run(self, evaluation_id: str) -> RunDirectory | None:
        doc = self.store.get_evaluation(evaluation_id)
        return self._run_of(doc) if doc else None

    def _view(self, doc: dict) -> EvaluationView:
        req = doc.get("request") or {}
        view = self._run_of(doc).view(state=doc.get("status"), extra={
            "tasks": req.get("tasks"), "episodes_total": doc.get("episodes_total"),
            "created_at": doc.get("created_at"), "reason": doc.get("reason"), "source": "API"})
        view.modes = list(req.get("modes") or view.modes)
        return view

    def _api_view(self, rows: list[dict]) -> EvaluationView:
        """The pseudo-evaluation of the API's episodes ``rows``."""
        done = [r for r in rows if r.get("status") != "running"]
        summary = summarize([r for r in done if r.get("status") == "completed"]) if done else {"modes": {}}
        return EvaluationView(
            id=API_EPISODES, state="running" if len(done) < len(rows) else "completed",
            modes=sorted({r.get("mode") for r in rows if r.get("mode")}), tasks="POST /v1/episodes", seeds=0,
            episodes_done=len(done), episodes_total=len(rows), **mode_figures(summary),
            created_at=max((r.get("created_at") or 0.0 for r in rows), default=None), source="API episodes")

    def evaluations(self) -> list[EvaluationView]:
        views = [self._view(doc) for doc in self.store.records("evaluation")]
        views.sort(key=lambda v: -(v.created_at or 0.0))
        episodes = self.store.records("episode")
        if episodes:
            views.insert(0, self._api_view(episodes))
        return views

    def evaluation(self, evaluation_id: str) -> EvaluationView | None:
        if evaluation_id == API_EPISODES:
            return self._api_view(self.store.records("episode"))
        doc = self.store.get_evaluation(evaluation_id)
        return self._view(doc) if doc else None

    def episodes(self, evaluation_id: str) -> list[dict] | None:
        if evaluation_id == API_EPISODES:
            return sorted(self.store.records("episode"), key=lambda r: r.get("created_at") or 0.0)
        return super().episodes(evaluation_id)

    def episode(self, evaluation_id: str, key: str) -> dict | None:
        if evaluation_id == API_EPISODES:
            return self.store.get_episode(key)
        return super().episode(evaluation_id, key)

    def frame(self, evaluation_id: str, key: str, name: str) -> bytes | None:
        if evaluation_id == API_EPISODES:
            return self.store.frames(key).png(name) if valid_frame_name(name) else None
        return super().frame(evaluation_id, key, name)

    def media(self, evaluation_id: str, key: str, suffix: str) -> Path | None:
        return None if evaluation_id == API_EPISODES else super().media(evaluation_id, key, suffix)


__all__ = [
    "API_EPISODES", "RUN_PLAN", "Catalog", "DirectoryCatalog", "EvaluationView", "NotARunDirectory", "ResultsFile",
    "RunDirectory", "RunsCatalog", "StoreCatalog", "episode_key", "episode_row", "failure_cause",
    "find_run_directories", "mode_figures", "parse_episode_key", "valid_frame_name",
]
