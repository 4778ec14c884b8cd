"""``reflectvlm eval``: a batch evaluation of one or more planner modes;
``reflectvlm eval-loops``: where an evaluated policy loops, and what the expert would
do there."""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import sys
import threading
from pathlib import Path

from ..episode import MAX_STEPS
from ..loops import ASKED_STEPS, LOOP_WINDOW
from ..planners.vlm import AVOID_REFUSED_HELP, DEFAULT_HORIZON
from ..video import DEFAULT_FPS, MAX_FPS, MIN_FPS
from .common import StopOnSignals, same_command, service_call_options


def _eval(args: argparse.Namespace) -> int:
    from services.sim_worker.assembly.tasksets import EVAL_INIT_SEEDS, task_set

    from ..evaluate import evaluate, markdown_table
    from ..planners import PLANNERS, create_planner, parse_modes
    from ..planners.vlm import MAX_REFLECT_ROUNDS
    from ..processes import start_service
    from ..roles import ROLES, Roles, RoleSources

    try:
        modes = parse_modes(args.mode)
        seeds = task_set(args.tasks, args.limit)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    if not 1 <= args.seeds <= len(EVAL_INIT_SEEDS):
        raise SystemExit(f"--seeds must be 1..{len(EVAL_INIT_SEEDS)}, got {args.seeds}")
    init_seeds = list(EVAL_INIT_SEEDS[: args.seeds])
    if not 1 <= args.reflect_rounds <= MAX_REFLECT_ROUNDS:
        raise SystemExit(f"--reflect-rounds must be 1..{MAX_REFLECT_ROUNDS}, got {args.reflect_rounds}")
    if args.video and args.filmstrips < 1:
        raise SystemExit(f"--video makes videos of the episodes whose frames are kept: give --filmstrips N with "
                         f"N >= 1 (the first N tasks), got --filmstrips {args.filmstrips}")
    if not MIN_FPS <= args.video_fps <= MAX_FPS:
        raise SystemExit(f"--video-fps must be in [{MIN_FPS:g}, {MAX_FPS:g}] steps a second, got {args.video_fps}")
    needs = set().union(*(PLANNERS[m].needs for m in modes))
    out = Path(args.out)
    started = []  # the local services this command starts where no URL is given and --in-process is not
    roles = None
    try:
        sim_urls = list(args.sim_url or [])
        if not sim_urls and not args.in_process:
            count = args.sim_workers or args.concurrency
            print(f"starting {count} local sim worker(s) ...", file=sys.stderr)
            # in sessions of their own: a Ctrl-C is this command's, which lets running episodes finish on them
            started += [start_service("sim-worker", log_dir=out / "logs", own_session=True) for _ in range(count)]
            sim_urls = [p.url for p in started]
        vlm_urls = list(args.vlm_url or [])
        policy_served = "policy" in needs and not args.in_process
        if not vlm_urls and (policy_served or ("zero_shot" in needs and not args.zero_shot_url)):
            started.append(_start_model_server("vlm-server", "VLM", args.checkpoint, args.torch_threads, out))
            vlm_urls = [started[-1].url]
        dyn_urls = list(args.dynamics_url or [])
        if "dynamics" in needs and not dyn_urls and not args.in_process:
            started.append(_start_model_server("dynamics-server", "DYN", args.dynamics_checkpoint, args.torch_threads,
                                               out))
            dyn_urls = [started[-1].url]
        roles = Roles(RoleSources(
            sim_urls=tuple(sim_urls), vlm_urls=() if args.in_process else tuple(vlm_urls),
            dynamics_urls=tuple(dyn_urls), in_process=frozenset(ROLES) if args.in_process else frozenset(),
            checkpoint=args.checkpoint, dynamics_checkpoint=args.dynamics_checkpoint,
            torch_threads=args.torch_threads, call_options=service_call_options()))
        roles.planner_roles(needs)  # load the models now: a bad checkpoint fails here, not each episode
        zero_shot = None
        if "zero_shot" in needs:
            from services.common.settings import load_settings

            from ..settings import ZeroShotSettings

            zero_shot = load_settings(ZeroShotSettings, base_url=args.zero_shot_url or f"{vlm_urls[0]}/v1")

        def make_planner(mode: str):
            return create_planner(mode, **roles.planner_roles(PLANNERS[mode].needs | {"sim"}), horizon=args.horizon,
                                  reflect_rounds=args.reflect_rounds, avoid_refused=args.avoid_refused,
                                  iterations=args.mcts_iterations,
                                  zero_shot=zero_shot, seed=0)

        stop = threading.Event()
        with StopOnSignals(stop, f"stopping. No new episode starts; the running ones finish (cut after "
                                 f"{args.stop_grace:g} s). Ctrl-C again cuts them now.",
                           "cutting the running episodes at their next step") as signals:
            try:
                summary = evaluate(modes, seeds, init_seeds, make_planner, roles.sim, out,
                                   concurrency=args.concurrency, max_steps=args.max_steps, progress=not args.quiet,
                                   filmstrips=args.filmstrips, stop=stop, stop_grace_s=args.stop_grace,
                                   video=args.video, video_fps=args.video_fps,
                                   tasks_label=args.tasks + (f" (first {args.limit})" if args.limit else ""))
            except KeyboardInterrupt:  # a second Ctrl-C: the running episodes were cut; summary.json is written
                signals.signum = signals.signum or signal.SIGINT
                summary = json.loads((out / "summary.json").read_text())
    finally:
        if roles is not None:
            roles.close()
        for proc in reversed(started):
            proc.stop()
    print(markdown_table(summary))
    for mode, m in summary["modes"].items():
        print(f"\n{mode}: steps per episode {json.dumps(m['steps_histogram'])}; "
              f"pieces per board {json.dumps(m['pieces_histogram'])}")
        for case in m["unsolved"][:10]:
            print(f"  unsolved: task {case['task']} init_seed {case['init_seed']} after {case['steps']} steps")
        if len(m["unsolved"]) > 10:
            print(f"  ... and {len(m['unsolved']) - 10} more unsolved (summary.json lists them)")
        for case in m["failures"]:
            print(f"  failed: task {case['task']} init_seed {case['init_seed']}: {case['reason']}")
    print(f"\nwrote {out / 'results.jsonl'}, {out / 'summary.json'}, {out / 'results.md'}")
    if summary.get("stopped"):
        again = same_command("eval", f"reflectvlm eval ... --out {shlex.quote(str(out))} (the same options)")
        print(f"\nstopped: {summary['episodes_run_now']} episodes finished now, {summary['episodes_unrun']} not run "
              "(not written: results.jsonl and summary.json hold the finished ones only).\n"
              f"to resume, run the same command again (the episodes finished in {out} are skipped):\n"
              f"  {again}")
    return signals.exit_code


def _start_model_server(service: str, prefix: str, checkpoint: str | None, threads: int, out: Path):
    """A local model server (``REFLECTVLM_<prefix>_*``) for a mode that needs one and was given no URL."""
    from ..processes import start_service

    env = {f"REFLECTVLM_{prefix}_TORCH_THREADS": str(threads)}
    if checkpoint:
        env[f"REFLECTVLM_{prefix}_CHECKPOINT"] = checkpoint
    print(f"starting a local {service} ...", file=sys.stderr)
    return start_service(service, log_dir=out / "logs", extra_env=env, timeout=300, own_session=True)


def _eval_loops(args: argparse.Namespace) -> int:
    from ..envs.assembly import connect_sim
    from ..evaluate import RESULTS, load_results
    from ..loops import loop_episodes, markdown, replay_loops, summarise

    results = Path(args.results)
    if not (results / RESULTS).exists():
        raise SystemExit(f"{results} holds no {RESULTS}: expected the --out directory of a `reflectvlm eval` "
                         "(or a DAgger iteration's eval/ directory)")
    rows = list(load_results(results).values())
    try:
        loops = loop_episodes(rows, args.mode, args.max_steps, args.window)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    if not any(r.get("mode") == args.mode for r in rows):
        modes = sorted({r.get("mode") for r in rows})
        raise SystemExit(f"{results / RESULTS} has no {args.mode!r} episodes; its modes: {', '.join(modes)}")
    sim, owned = connect_sim(args.sim_url)
    try:
        replay = replay_loops(loops, sim, args.asked)
    finally:
        if owned:
            sim.close()
    summary = summarise(rows, loops, replay, args.mode, args.max_steps)
    print(markdown(summary))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    return 0


def add_commands(sub) -> None:
    ev = sub.add_parser("eval", help="batch evaluation of one or more modes")
    ev.add_argument("--mode", action="append", required=True, help="planner mode(s); repeat or comma-separate")
    ev.add_argument("--tasks", default="eval100", help="task set: eval100, eval<N>, train, seeds:<a>-<b>, hard:<a>-<b>")
    ev.add_argument("--limit", type=int, default=0, help="only the first N tasks of the set")
    ev.add_argument("--seeds", type=int, default=1, help="seed runs (init_seed 0..N-1), at most 5")
    ev.add_argument("--concurrency", type=int, default=2, help="episodes in parallel")
    ev.add_argument("--out", required=True, help="output directory (a rerun skips finished episodes)")
    ev.add_argument("--sim-url", action="append", help="sim worker URL(s); default: start local workers")
    ev.add_argument("--sim-workers", type=int, default=0, help="local sim workers to start (default: concurrency)")
    ev.add_argument("--in-process", action="store_true",
                    help="run the simulator and the VLM in this process, no HTTP")
    ev.add_argument("--vlm-url", action="append", help="VLM server URL(s); default: start a local one when needed")
    ev.add_argument("--checkpoint", help="VLM checkpoint directory (default: the VLM server settings' checkpoint)")
    ev.add_argument("--dynamics-url", action="append",
                    help="dynamics server URL(s) for reflect-diffusion; default: start a local one when needed")
    ev.add_argument("--dynamics-checkpoint", help="dynamics checkpoint directory (default: the server settings')")
    ev.add_argument("--zero-shot-url", help="OpenAI-compatible base URL for mode zero-shot (default: our VLM server)")
    ev.add_argument("--horizon", type=int, default=DEFAULT_HORIZON, help="reflection horizon H")
    ev.add_argument("--reflect-rounds", type=int, default=1,
                    help="reflect-* modes: reflect again on a revised plan, up to R rounds per step (the paper: 1)")
    ev.add_argument("--avoid-refused", action="store_true", help=AVOID_REFUSED_HELP)
    ev.add_argument("--mcts-iterations", type=int, default=50)
    ev.add_argument("--torch-threads", type=int, default=1, help="torch threads of the VLM (in process or started)")
    ev.add_argument("--filmstrips", type=int, default=3, help="keep frames and draw filmstrips for the first N tasks")
    ev.add_argument("--video", action="store_true",
                    help="also write an H.264 video of each episode whose frames are kept, beside its filmstrip "
                         "(filmstrips/<mode>/<task>_<init>.mp4): goal, observation, imagined future, caption")
    ev.add_argument("--video-fps", type=float, default=DEFAULT_FPS,
                    help=f"steps per second of the --video videos (default {DEFAULT_FPS:g}: each step held 1 s)")
    ev.add_argument("--max-steps", type=int, default=MAX_STEPS)
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.add_argument("--stop-grace", type=float, default=30.0,
                    help="on Ctrl-C or SIGTERM, seconds the running episodes may take to finish before they are cut "
                         "at their next step (a second Ctrl-C cuts them at once); nothing unfinished is written")
    ev.set_defaults(func=_eval)

    lo = sub.add_parser("eval-loops", help="where an evaluated policy loops (failed at the step limit in a cycle of "
                                           "at most 2 actions), with the expert asked at the last steps of each")
    lo.add_argument("results", help="a `reflectvlm eval --out` directory (its results.jsonl)")
    lo.add_argument("--mode", default="propose", help="the evaluated mode to analyse")
    lo.add_argument("--window", type=int, default=LOOP_WINDOW, help="the last steps that must cycle")
    lo.add_argument("--asked", type=int, default=ASKED_STEPS, help="the last steps of a loop the expert is asked at")
    lo.add_argument("--max-steps", type=int, default=MAX_STEPS, help="the evaluation's step limit")
    lo.add_argument("--sim-url", action="append", help="sim worker URL(s); default: a simulator in this process")
    lo.add_argument("--json", help="also write the figures to this JSON file")
    lo.set_defaults(func=_eval_loops)
