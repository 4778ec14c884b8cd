"""Batch evaluation: many episodes in parallel, results on disk as they finish, a
rerun into the same directory skips what is done, one comparison table.

A stop (an event the caller sets: Ctrl-C, SIGTERM, a replica shutting down) schedules
no new episode; the running ones finish within ``stop_grace_s`` or are cut at their
next step boundary. A cut or unrun episode is never written as a result: results.jsonl
holds finished episodes only, summary.json covers them, and a rerun runs the rest.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import statistics
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path

from tqdm import tqdm

from services.common.schemas import TaskSpec

from .episode import MAX_STEPS, DirectoryFrames, EpisodeRecord, run_episode
from .planners.base import Planner
from .video import DEFAULT_FPS, MAX_FPS, MIN_FPS, NoFramesError, episode_video_frames, write_video

logger = logging.getLogger("reflectvlm.evaluate")

RESULTS = "results.jsonl"
SUMMARY = "summary.json"
TABLE = "results.md"
FRAMES = "frames"
FILMSTRIPS = "filmstrips"


@dataclass(frozen=True)
class EpisodeKey:
    mode: str
    task_seed: int
    init_seed: int

    @classmethod
    def of(cls, row: dict) -> EpisodeKey:
        return cls(row["mode"], int(row["task"]["seed"]), int(row["init_seed"]))


def episode_name(task_seed: int, init_seed: int) -> str:
    """``<task>_<init>``: the name of an episode's frames directory, filmstrip and video."""
    return f"{int(task_seed)}_{int(init_seed)}"


def frames_dir(out_dir: Path, mode: str, task_seed: int, init_seed: int) -> Path:
    """Where an episode's frames are kept (``frames/<mode>/<task>_<init>/``, when kept)."""
    return Path(out_dir) / FRAMES / mode / episode_name(task_seed, init_seed)


def filmstrip_path(out_dir: Path, mode: str, task_seed: int, init_seed: int) -> Path:
    """``filmstrips/<mode>/<task>_<init>.png`` (written when the frames are kept)."""
    return Path(out_dir) / FILMSTRIPS / mode / f"{episode_name(task_seed, init_seed)}.png"


def video_path(out_dir: Path, mode: str, task_seed: int, init_seed: int) -> Path:
    """``filmstrips/<mode>/<task>_<init>.mp4`` (written with ``video=True``, or by
    :func:`write_episode_video`)."""
    return filmstrip_path(out_dir, mode, task_seed, init_seed).with_suffix(".mp4")


def write_episode_video(out_dir: Path, row: dict, fps: float = DEFAULT_FPS) -> Path:
    """Write (or write again) the video of the episode ``row`` (a line of results.jsonl)
    of the evaluation in ``out_dir`` from its kept frames; returns its path
    (:func:`video_path`). :class:`~orchestrator.video.NoFramesError` when its frames
    were not kept."""
    key = EpisodeKey.of(row)
    directory = frames_dir(out_dir, key.mode, key.task_seed, key.init_seed)
    if not (directory / "goal.png").is_file():
        raise NoFramesError(f"no frames kept for {key.mode} task {key.task_seed} init seed {key.init_seed}: "
                            f"expected {directory}/goal.png (an evaluation keeps the frames of its first "
                            "--filmstrips N tasks only)")
    return write_video(video_path(out_dir, key.mode, key.task_seed, key.init_seed),
                       episode_video_frames(row, DirectoryFrames(directory)), fps)


class EpisodeCut(Exception):
    """An episode stopped at a step boundary because its evaluation is stopping (not a result)."""


def drop_torn_line(out_dir: Path) -> None:
    """Cut a torn last line (a crash mid-write) off results.jsonl, so the next row
    appended starts a line of its own."""
    path = out_dir / RESULTS
    if not path.exists():
        return
    with open(path, "rb+") as f:
        f.seek(0, 2)
        size = f.tell()
        if size == 0:
            return
        f.seek(size - 1)
        if f.read(1) == b"\n":
            return
        end = size
        while end > 0:  # back, a block at a time, to the last newline
            start = max(0, end - 65536)
            f.seek(start)
            cut = f.read(end - start).rfind(b"\n")
            if cut >= 0:
                f.truncate(start + cut + 1)
                return
            end = start
        f.truncate(0)


def load_results(out_dir: Path) -> dict[EpisodeKey, dict]:
    """The latest line per episode; a torn last line (a crash mid-write) is ignored."""
    rows: dict[EpisodeKey, dict] = {}
    path = out_dir / RESULTS
    if not path.exists():
        return rows
    for line in path.read_text().splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        rows[EpisodeKey.of(row)] = row
    return rows


def evaluate(
    modes: Sequence[str],
    task_seeds: Sequence[int],
    init_seeds: Sequence[int],
    make_planner: Callable[[str], Planner],
    make_sim: Callable[[], object],
    out_dir: Path,
    concurrency: int = 1,
    max_steps: int = MAX_STEPS,
    progress: bool = True,
    filmstrips: int = 0,
    stop: threading.Event | None = None,
    stop_grace_s: float = 0.0,
    video: bool = False,
    video_fps: float = DEFAULT_FPS,
    tasks_label: str | None = None,
) -> dict:
    """Run every (mode, task, init seed) not already completed in ``out_dir``; write
    each episode to results.jsonl as it ends, then summary.json and results.md.
    The episodes of the first ``filmstrips`` tasks keep their frames
    (``frames/<mode>/<task>_<init>/``) and get a filmstrip
    (``filmstrips/<mode>/<task>_<init>.png``); with ``video`` also a video beside it
    (``<task>_<init>.mp4``, ``video_fps`` steps a second; :mod:`orchestrator.video`).

    Once ``stop`` is set no episode starts; the running ones may finish for
    ``stop_grace_s``, then are cut at their next step boundary, and so are episodes that
    fail while stopping (the caller's clients refuse calls): neither is written. A
    KeyboardInterrupt here cuts at once, writes the summary and is raised again. The
    summary says ``stopped`` and how many episodes are ``episodes_unrun`` (a rerun
    into ``out_dir`` runs them)."""
    if video and not MIN_FPS <= video_fps <= MAX_FPS:
        raise ValueError(f"video_fps must be in [{MIN_FPS:g}, {MAX_FPS:g}] steps a second, got {video_fps}")
    out_dir.mkdir(parents=True, exist_ok=True)
    drop_torn_line(out_dir)
    done = {k for k, row in load_results(out_dir).items() if row.get("status") == "completed"}
    todo = [
        EpisodeKey(mode, seed, init)
        for init in init_seeds
        for mode in modes
        for seed in task_seeds
        if EpisodeKey(mode, seed, init) not in done
    ]
    plan = run_plan(modes, task_seeds, init_seeds, max_steps, tasks_label)
    write_run_plan(out_dir, plan)
    ended = "failed"  # unless the loop below ends, or is stopped
    stop = stop if stop is not None else threading.Event()
    cut = threading.Event()  # set: running episodes end at their next step, unwritten
    write_lock = threading.Lock()
    written = [0]
    local = threading.local()
    filmed = set(list(task_seeds)[: max(0, filmstrips)])

    def worker_clients():
        if not hasattr(local, "sim"):
            local.sim = make_sim()
            local.planners = {}
        return local

    def at_step(_record: EpisodeRecord) -> None:
        if cut.is_set():
            raise EpisodeCut("the evaluation is stopping")

    def run(key: EpisodeKey) -> dict | None:
        if stop.is_set():
            return None
        task = TaskSpec(seed=key.task_seed)
        frames = (DirectoryFrames(frames_dir(out_dir, key.mode, key.task_seed, key.init_seed))
                  if key.task_seed in filmed else None)
        try:
            clients = worker_clients()
            planner = clients.planners.get(key.mode) or clients.planners.setdefault(key.mode, make_planner(key.mode))
            row = run_episode(clients.sim, planner, task, key.init_seed, max_steps=max_steps, frames=frames,
                              on_step=at_step).to_json()
        except EpisodeCut:
            return None
        except Exception as exc:  # a dead service fails this episode, not the batch
            if stop.is_set():  # cut by the stop (the caller's clients refuse calls once stopping): not a result
                return None
            failed = EpisodeRecord(key.mode, task.model_dump(), key.init_seed, status="failed",
                                   reason=f"{type(exc).__name__}: {exc}")
            row = failed.to_json()
        if frames is not None and row["status"] == "completed":
            from .filmstrip import render_filmstrip

            strip = filmstrip_path(out_dir, key.mode, key.task_seed, key.init_seed)
            strip.parent.mkdir(parents=True, exist_ok=True)
            strip.write_bytes(render_filmstrip(row, frames))
            if video:
                try:
                    write_episode_video(out_dir, row, video_fps)
                except Exception as exc:  # a video that cannot be made costs the video, not the result
                    logger.warning("no video of %s task %s init seed %s: %s: %s", key.mode, key.task_seed,
                                   key.init_seed, type(exc).__name__, exc)
        with write_lock, open(out_dir / RESULTS, "a") as f:
            f.write(json.dumps(row) + "\n")
            f.flush()
            written[0] += 1
        return row

    started = time.perf_counter()
    workers = max(1, concurrency)
    queue = iter(todo)
    running: set[Future] = set()
    stopped_at: float | None = None
    bar = tqdm(total=len(todo), desc="episodes", unit="ep", disable=not progress)
    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        while True:
            # at most one queued episode per worker: a stop leaves no backlog behind it to wait for
            while len(running) < workers and not stop.is_set():
                key = next(queue, None)
                if key is None:
                    break
                running.add(pool.submit(run, key))
            if not running:
                break
            finished, running = wait(running, timeout=0.2, return_when=FIRST_COMPLETED)
            for future in finished:
                row = future.result()
                if row is not None:
                    bar.set_postfix_str(f"{row['mode']} {row['task']['seed']}/{row['init_seed']} "
                                        f"{'ok' if row['success'] else row['status']}")
                    bar.update(1)
            if stop.is_set():
                stopped_at = time.monotonic() if stopped_at is None else stopped_at
                if time.monotonic() - stopped_at >= stop_grace_s:
                    cut.set()
        ended = "completed"
    except BaseException as exc:  # KeyboardInterrupt (a second Ctrl-C): cut now, keep and summarize what finished
        stop.set()
        cut.set()
        if isinstance(exc, KeyboardInterrupt):
            ended = "interrupted"
        raise
    finally:
        pool.shutdown(wait=True)  # only the running episodes, each ending at its next step once cut
        bar.close()
        summary = _write_summary(out_dir, modes, task_seeds, init_seeds, max_steps, started, written[0],
                                 len(todo) - written[0])
        if ended == "completed" and summary["stopped"]:
            ended = "interrupted"
        write_run_plan(out_dir, {**plan, "status": ended, "finished_at": time.time()})
    return summary


RUN_PLAN = "run.json"


def run_plan(modes: Sequence[str], task_seeds: Sequence[int], init_seeds: Sequence[int], max_steps: int,
             tasks_label: str | None = None) -> dict:
    """What an evaluation sets out to run, and who runs it (``run.json``: the viewer shows
    its progress and tells a running evaluation from one whose process died)."""
    return {
        "status": "running",
        "modes": list(modes),
        "tasks": tasks_label or f"{len(task_seeds)} tasks",
        "task_seeds": [int(s) for s in task_seeds],
        "init_seeds": [int(s) for s in init_seeds],
        "max_steps": max_steps,
        "episodes_total": len(modes) * len(task_seeds) * len(init_seeds),
        "started_at": time.time(),
        "pid": os.getpid(),
        "host": socket.gethostname(),
    }


def write_run_plan(out_dir: Path, plan: dict) -> None:
    tmp = out_dir / f".{RUN_PLAN}.tmp"
    tmp.write_text(json.dumps(plan, indent=1) + "\n")
    tmp.replace(out_dir / RUN_PLAN)


def _write_summary(out_dir: Path, modes: Sequence[str], task_seeds: Sequence[int], init_seeds: Sequence[int],
                   max_steps: int, started: float, run_now: int, unrun: int) -> dict:
    wanted = {EpisodeKey(mode, seed, init) for mode in modes for seed in task_seeds for init in init_seeds}
    rows = [row for key, row in load_results(out_dir).items() if key in wanted]
    summary = summarize(rows, max_steps)
    summary["wall_s"] = round(time.perf_counter() - started, 2)
    summary["episodes_run_now"] = run_now
    summary["episodes_unrun"] = unrun
    summary["stopped"] = unrun > 0
    (out_dir / SUMMARY).write_text(json.dumps(summary, indent=2) + "\n")
    (out_dir / TABLE).write_text(markdown_table(summary) + "\n")
    return summary


def summarize(rows: list[dict], max_steps: int = MAX_STEPS) -> dict:
    """Per mode: success mean and std over init seeds, steps, episodes that ran to
    the ``max_steps`` limit unsolved, how often reflection revised, time per step."""
    modes: dict[str, dict] = {}
    for mode in sorted({r["mode"] for r in rows}):
        mine = [r for r in rows if r["mode"] == mode]
        completed = [r for r in mine if r["status"] == "completed"]
        by_seed: dict[int, list[bool]] = {}
        for r in completed:
            by_seed.setdefault(r["init_seed"], []).append(bool(r["success"]))
        rates = [100.0 * sum(v) / len(v) for _, v in sorted(by_seed.items())]
        steps = [r["num_steps"] for r in completed]
        total_steps = max(1, sum(steps))
        components: dict[str, float] = {}
        for r in completed:
            for name, seconds in r["time_s"].items():
                components[name] = components.get(name, 0.0) + seconds
        step_rows = [s for r in completed for s in r.get("steps", [])]
        modes[mode] = {
            "episodes": len(mine),
            "completed": len(completed),
            "failed": len(mine) - len(completed),
            "failures": [
                {"task": r["task"]["seed"], "init_seed": r["init_seed"], "reason": r["reason"]}
                for r in mine if r["status"] != "completed"
            ],
            "success_rate": statistics.fmean(rates) if rates else 0.0,
            "success_std": statistics.pstdev(rates) if len(rates) > 1 else 0.0,
            "success_by_seed": rates,
            "steps_mean": statistics.fmean(steps) if steps else 0.0,
            "steps_median": statistics.median(steps) if steps else 0.0,
            "at_step_limit": sum(1 for r in completed if not r["success"] and r["num_steps"] >= max_steps),
            "steps_successful_mean": statistics.fmean([r["num_steps"] for r in completed if r["success"]] or [0]),
            "time_per_step_s": {k: v / total_steps for k, v in sorted(components.items())},
            # how often reflection changed the proposal, and its calls per step (0 for modes that never reflect)
            "revised_per_step": sum(1 for s in step_rows if s.get("proposed")) / max(1, len(step_rows)),
            "reflections_per_step": sum(s.get("reflections", 0) for s in step_rows) / max(1, len(step_rows)),
            "pieces_histogram": _histogram(r["num_pieces"] for r in completed),
            "steps_histogram": _histogram(r["num_steps"] for r in completed),
            "unsolved": [
                {"task": r["task"]["seed"], "init_seed": r["init_seed"], "steps": r["num_steps"]}
                for r in completed if not r["success"]
            ],
            "model_versions": sorted({f"{k}={v}" for r in completed for k, v in r.get("model_versions", {}).items()}),
        }
    return {"modes": modes}


def _histogram(values) -> dict[str, int]:
    counts: dict[int, int] = {}
    for v in values:
        counts[v] = counts.get(v, 0) + 1
    return {str(k): counts[k] for k in sorted(counts)}


def markdown_row(cells: Sequence[str]) -> str:
    """One markdown table row."""
    return "| " + " | ".join(cells) + " |"


def markdown_header(cells: Sequence[str]) -> list[str]:
    """A markdown table's header row and the rule under it."""
    return [markdown_row(cells), "|" + "---|" * len(cells)]


def markdown_table(summary: dict) -> str:
    components = sorted({c for m in summary["modes"].values() for c in m["time_per_step_s"]})
    header = ["mode", "episodes", "success % (mean ± std over seeds)", "steps (mean)", "at step limit",
              "revised/step", "time/step s"]
    header += [f"{c} s/step" for c in components] + ["failed", "models"]
    lines = markdown_header(header)
    for mode, m in summary["modes"].items():
        per_step = m["time_per_step_s"]
        cells = [
            mode,
            str(m["completed"]),
            f"{m['success_rate']:.1f} ± {m['success_std']:.1f}",
            f"{m['steps_mean']:.1f}",
            str(m.get("at_step_limit", "-")),  # summaries written before these figures lack them
            f"{m['revised_per_step']:.3f}" if "revised_per_step" in m else "-",
            f"{sum(per_step.values()):.3f}",
        ]
        cells += [f"{per_step.get(c, 0.0):.3f}" for c in components]
        cells += [str(m["failed"]), ", ".join(m["model_versions"]) or "-"]
        lines.append(markdown_row(cells))
    return "\n".join(lines)
