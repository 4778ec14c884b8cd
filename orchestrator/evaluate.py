"""Batch evaluation: many episodes in parallel, results on disk as they finish, a
rerun into the same directory skips what is done, one comparison table.

A stop (an event the caller sets: Ctrl-C, SIGTERM, a replica shutting down) schedules
no new episode; the running ones finish within ``stop_grace_s`` or are cut at their
next step boundary. A cut or unrun episode is never written as a result: results.jsonl
holds finished episodes only, summary.json covers them, and a rerun runs the rest.
"""

from __future__ import annotations

import json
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
) -> dict:
    """Run every (mode, task, init seed) not already completed in ``out_dir``; write
    each episode to results.jsonl as it ends, then summary.json and results.md.
    The episodes of the first ``filmstrips`` tasks keep their frames
    (``frames/<mode>/<task>_<init>/``) and get a filmstrip
    (``filmstrips/<mode>/<task>_<init>.png``).

    Once ``stop`` is set no episode starts; the running ones may finish for
    ``stop_grace_s``, then are cut at their next step boundary, and so are episodes that
    fail while stopping (the caller's clients refuse calls): neither is written. A
    KeyboardInterrupt here cuts at once, writes the summary and is raised again. The
    summary says ``stopped`` and how many episodes are ``episodes_unrun`` (a rerun
    into ``out_dir`` runs them)."""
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
        name = f"{key.task_seed}_{key.init_seed}"
        frames = DirectoryFrames(out_dir / FRAMES / key.mode / name) if key.task_seed in filmed else None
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

            strip = out_dir / FILMSTRIPS / key.mode / f"{name}.png"
            strip.parent.mkdir(parents=True, exist_ok=True)
            strip.write_bytes(render_filmstrip(row, frames))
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
    except BaseException:  # KeyboardInterrupt (a second Ctrl-C): cut now, keep and summarize what finished
        stop.set()
        cut.set()
        raise
    finally:
        pool.shutdown(wait=True)  # only the running episodes, each ending at its next step once cut
        bar.close()
        summary = _write_summary(out_dir, modes, task_seeds, init_seeds, max_steps, started, written[0],
                                 len(todo) - written[0])
    return summary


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


def markdown_table(summary: dict) -> str:
    components = sorted({c for m in summary["modes"].values() for c in m["time_per_step_s"]})
    header = ["mode", "episodes", "success % (mean ± std over seeds)", "steps (mean)", "at step limit",
              "revised/step", "time/step s"]
    header += [f"{c} s/step" for c in components] + ["failed", "models"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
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
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
