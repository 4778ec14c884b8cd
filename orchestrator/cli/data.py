"""The data commands: ``collect`` (expert rollouts into LLaVA examples), ``render-goals``,
``collect-transitions`` (the dynamics model's data), ``export-lerobot`` (collected data as a
LeRobot dataset)."""

from __future__ import annotations

import argparse
import json
import signal
import threading
from pathlib import Path

from services.sim_worker.assembly.tasksets import HELD_OUT_FROM

from ..episode import MAX_STEPS
from ..planners.vlm import DEFAULT_HORIZON
from .common import StopOnSignals, same_command, service_call_options


def _collect(args: argparse.Namespace) -> int:
    from ..data.collect import LLAVA_FILE, MANIFEST_FILE, CollectRequest, collect

    try:
        request = CollectRequest(out_dir=Path(args.out), tasks=args.tasks, inits=args.inits, limit=args.limit,
                                 workers=args.workers, horizon=args.horizon, image_size=args.image_size,
                                 max_steps=args.max_steps, policy=args.policy, sim_urls=tuple(args.sim_url or ()),
                                 noise=args.noise, sim_options=service_call_options() if args.sim_url else {})
        manifest, signals = _stoppable(lambda stop: collect(request, progress=not args.quiet, stop=stop))
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    out = Path(args.out)
    if manifest is None:
        return _cut(signals, f"{out / LLAVA_FILE} and {out / MANIFEST_FILE}",
                    same_command("collect", request.command()))
    run = manifest["run"]
    print(f"collected {run['episodes_new']} new episode(s), {run['steps_new']} steps in {run['wall_s']:.1f} s "
          f"({run['steps_per_s']:.2f} steps/s); skipped {manifest['episodes_skipped']} already complete")
    print(f"dataset: {manifest['episodes']} episodes, {manifest['steps']} steps, "
          f"{manifest['examples']['propose']} propose + {manifest['examples']['reflect']} reflect examples")
    for case in run["failures"]:
        print(f"  failed: task {case['task']} init_seed {case['init_seed']}: {case['reason']}")
    print(f"wrote {out / LLAVA_FILE}, {out / MANIFEST_FILE}")
    _say_stopped(manifest, same_command("collect", request.command()))
    return signals.exit_code or (1 if run["failures"] else 0)


_STOPPING = ("stopping. No new episode starts; the running ones finish, then the dataset and the manifest of the "
             "finished ones are written. A second Ctrl-C or SIGTERM cuts them now.")
_CUTTING = "cutting the running episodes now (a cut episode leaves no record; a rerun runs it)"


def _stoppable(collect) -> tuple[dict | None, StopOnSignals]:
    """``collect(stop)`` with SIGINT and SIGTERM stopping it (the first: no new
    episode, the running ones finish; the second: cut now, and None for the manifest)."""
    stop = threading.Event()
    with StopOnSignals(stop, _STOPPING, _CUTTING) as signals:
        try:
            return collect(stop), signals
        except KeyboardInterrupt:  # the second signal
            signals.signum = signals.signum or signal.SIGINT
            return None, signals


def _cut(signals: StopOnSignals, unwritten: str, command: str) -> int:
    """Say what a second signal left (the finished episodes; not ``unwritten``) and how to resume."""
    print(f"cut: the running episodes left no record; {unwritten} not written this time (the finished episodes are "
          "on disk)")
    print(f"resume with: {command}  (finished episodes are skipped)")
    return signals.exit_code


def _say_stopped(manifest: dict, command: str) -> None:
    """After a first signal: what finished, what did not run, and how to resume."""
    if manifest["stopped"]:
        print(f"stopped: {manifest['episodes_new']} episode(s) finished now, {manifest['episodes_unrun']} not run "
              "(no record of them); the manifest covers the finished ones")
        print(f"resume with: {command}  (finished episodes are skipped)")


def _render_goals(args: argparse.Namespace) -> int:
    from services.sim_worker.goal_renders import render_goal_shards

    try:
        first, last = (int(x) for x in args.seeds.split("-"))
        report = render_goal_shards(first, last, args.out, inits=args.inits, shard_size=args.shard_size,
                                    workers=args.workers, progress=not args.quiet)
    except ValueError as exc:
        raise SystemExit(f"render-goals: {exc} (--seeds is FIRST-LAST, e.g. 3000-12999)") from exc
    print(json.dumps(report, indent=2))
    return 0


def _collect_transitions(args: argparse.Namespace) -> int:
    from services.dynamics_server.data import INDEX_FILE

    from ..data.transitions import MANIFEST_FILE, TransitionRequest, collect_transitions, parse_p

    try:
        request = TransitionRequest(out_dir=Path(args.out), tasks=args.tasks, inits=args.inits, p=parse_p(args.p),
                                    workers=args.workers, image_size=args.image_size, max_steps=args.max_steps,
                                    limit=args.limit, held_out_from=args.held_out_from,
                                    sim_urls=tuple(args.sim_url or ()),
                                    sim_options=service_call_options() if args.sim_url else {})
        manifest, signals = _stoppable(lambda stop: collect_transitions(request, progress=not args.quiet, stop=stop))
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    out = Path(args.out)
    if manifest is None:
        return _cut(signals, f"{out / INDEX_FILE} and {out / MANIFEST_FILE}",
                    same_command("collect-transitions", request.command()))
    run = manifest["run"]
    print(f"collected {manifest['episodes_new']} new episode(s), {run['steps_new']} steps in {run['wall_s']:.1f} s "
          f"({run['steps_per_s']:.2f} steps/s); skipped {manifest['episodes_skipped']} already complete")
    print(f"dataset: {manifest['transitions']} transitions ({manifest['by_split']['train']} train, "
          f"{manifest['by_split']['held_out']} held out) from {manifest['episodes']} episodes on "
          f"{manifest['boards']} boards; by p {json.dumps(manifest['by_p'])}")
    for case in run["failures"]:
        print(f"  failed: task {case['task']} init_seed {case['init_seed']} p {case['p']}: {case['reason']}")
    print(f"wrote {out / INDEX_FILE}, {out / MANIFEST_FILE}")
    _say_stopped(manifest, same_command("collect-transitions", request.command()))
    return signals.exit_code or (1 if run["failures"] else 0)


def _export_lerobot(args: argparse.Namespace) -> int:
    from ..data.lerobot import LeRobotExport, export_lerobot

    try:
        request = LeRobotExport(data_dir=Path(args.data), out_dir=Path(args.out), overwrite=args.overwrite,
                                data_file_mb=args.data_file_mb, chunk_size=args.chunk_size)
        summary = export_lerobot(request, progress=not args.quiet)
    except (ValueError, FileNotFoundError) as exc:
        raise SystemExit(f"export-lerobot: {exc}") from exc
    print(f"exported {summary['episodes']} episodes ({summary['episodes_successful']} successful), "
          f"{summary['frames']} frames, {summary['tasks']} tasks from the {summary['kind']} {args.data}")
    print(f"wrote a LeRobot {summary['codebase_version']} dataset at {args.out} "
          f"({len(summary['data_files'])} data file(s))")
    print(f"push it with: huggingface-cli upload <user>/<name> {args.out} --repo-type dataset  (`hf upload` with "
          f"huggingface_hub 1.0 or later), then tag it {summary['codebase_version']} (docs/vlm.md, the LeRobot export)")
    return 0


def add_commands(sub) -> None:
    co = sub.add_parser("collect", help="roll out the expert and build the LLaVA training set")
    co.add_argument("--tasks", default="train", help="task set: train, eval<N>, seeds:<a>-<b>, hard:<a>-<b>")
    co.add_argument("--inits", type=int, default=5, help="init seeds 0..N-1 per task")
    co.add_argument("--workers", type=int, default=2, help="worker processes, one simulator each")
    co.add_argument("--out", required=True, help="output directory (a rerun skips finished episodes)")
    co.add_argument("--horizon", type=int, default=DEFAULT_HORIZON,
                    help="reflection horizon H (plan length, future frame t+H)")
    co.add_argument("--image-size", type=int, default=224, help="square frame side in pixels")
    co.add_argument("--sim-url", action="append", help="sim worker URL(s); default: a simulator in each worker")
    co.add_argument("--limit", type=int, default=0, help="only the first N tasks of the set")
    from ..data.collect import POLICIES

    co.add_argument("--policy", default="expert", choices=sorted(POLICIES),
                    help="policy that acts (every state is labelled by the expert either way)")
    co.add_argument("--noise", type=float, default=0.25,
                    help="noisy-expert: probability of a random action (not done) at each step; "
                         "hasty-expert: of picking up and inserting a piece whose predecessor is missing "
                         "where the expert picks up")
    co.add_argument("--max-steps", type=int, default=MAX_STEPS)
    co.add_argument("--quiet", action="store_true", help="no progress bar")
    co.set_defaults(func=_collect)

    rg = sub.add_parser("render-goals", help="render the goal frames of many boards (no rollouts) into resumable "
                        "shards, for pretrain-heights")
    rg.add_argument("--seeds", required=True, help="board seeds FIRST-LAST, inclusive (training boards: not 900-999)")
    rg.add_argument("--out", required=True)
    rg.add_argument("--inits", type=int, default=1, help="board poses per board (init seeds 0..N-1)")
    rg.add_argument("--shard-size", type=int, default=250, help="boards per shard (the unit of resuming)")
    rg.add_argument("--workers", type=int, default=1)
    rg.add_argument("--quiet", action="store_true")
    rg.set_defaults(func=_render_goals)

    ct = sub.add_parser("collect-transitions",
                        help="roll out sub-optimal (noised expert) policies: (I_t, a_t, I_t+1) for the dynamics model")
    ct.add_argument("--tasks", default="seeds:0-99", help="task set: train, eval<N>, seeds:<a>-<b>, hard:<a>-<b>")
    ct.add_argument("--inits", type=int, default=1, help="init seeds 0..N-1 per task and p")
    ct.add_argument("--p", default="0.2,0.5,0.7,0.9,1.0",
                    help="probabilities of replacing the expert's action by a random one (one episode each)")
    ct.add_argument("--workers", type=int, default=2, help="worker processes, one simulator each")
    ct.add_argument("--out", required=True, help="output directory (a rerun skips finished episodes)")
    ct.add_argument("--image-size", type=int, default=224, help="square frame side in pixels")
    ct.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ct.add_argument("--limit", type=int, default=0, help="only the first N tasks of the set")
    ct.add_argument("--held-out-from", type=int, default=HELD_OUT_FROM, help="task seeds >= this are marked held out")
    ct.add_argument("--sim-url", action="append", help="sim worker URL(s); default: a simulator in each worker")
    ct.add_argument("--quiet", action="store_true", help="no progress bar")
    ct.set_defaults(func=_collect_transitions)

    lr = sub.add_parser("export-lerobot", help="write collected expert or DAgger data as a LeRobot dataset "
                        "(codebase v3.0: meta/, data/ parquet with the frames embedded)")
    lr.add_argument("data", help="a collect output, a DAgger job, or a DAgger run, iteration or rollouts directory")
    lr.add_argument("--out", required=True, help="the dataset's directory (new or empty)")
    lr.add_argument("--overwrite", action="store_true", help="replace a LeRobot dataset already at --out")
    lr.add_argument("--data-file-mb", type=float, default=100.0,
                    help="a data parquet file takes episodes until the next would pass this size")
    lr.add_argument("--chunk-size", type=int, default=1000, help="data files per chunk directory")
    lr.add_argument("--quiet", action="store_true", help="no progress bar")
    lr.set_defaults(func=_export_lerobot)
