"""The DAgger subcommands of ``reflectvlm`` (``worker``, ``dagger``, ``dagger-eval``, ``dagger-export``,
``dagger-restore``, ``dagger-table``), added to the parser by :func:`add_dagger_commands`; the options of ``dagger`` and
``dagger-eval`` come from their tables (:mod:`orchestrator.dagger.config`). Thin: parse, then call."""

from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

from orchestrator.dagger.config import DaggerConfig, EvalSpec
from orchestrator.dagger.report import TABLE_METRICS

from .common import DefaultsHelpFormatter, StopOnSignals, same_command


def _worker(args: argparse.Namespace) -> int:
    from orchestrator.dagger.worker import run_worker
    from orchestrator.settings import WorkerSettings
    from services.common.settings import SettingsError, load_settings

    overrides = {k: v for k, v in (("queue", args.queue), ("redis_url", args.redis_url)) if v}
    try:
        settings = load_settings(WorkerSettings, **overrides)
    except SettingsError as exc:
        raise SystemExit(str(exc)) from exc
    return run_worker(settings, burst=args.burst, name=args.name)


def _dagger(args: argparse.Namespace) -> int:
    from orchestrator.dagger.jobs import QueueUnavailable
    from orchestrator.dagger.loop import DaggerStopped, run_dagger
    from orchestrator.dagger.state import DaggerError
    from orchestrator.settings import WorkerSettings
    from services.common.http import configure_logging
    from services.common.settings import SettingsError, load_settings

    overrides = {k: v for k, v in (("queue", args.queue), ("redis_url", args.redis_url)) if v}
    try:
        settings = load_settings(WorkerSettings, **overrides)
        config = DaggerConfig.from_args(args)
    except (SettingsError, ValueError) as exc:
        raise SystemExit(str(exc)) from exc
    configure_logging(settings.log_level, json_lines=False)
    again = same_command("dagger", config.command())
    stop = threading.Event()
    with StopOnSignals(stop, f"stopping at the current phase's next safe point (no new job is enqueued; the local "
                             f"workers finish their running jobs, training writes a resume point, evaluation "
                             f"episodes get {args.stop_grace:g} s). A second Ctrl-C or SIGTERM stops at once.",
                       "stopping now (the state stays as it was; the phase runs again on resume)") as signals:
        try:
            summary = run_dagger(config, settings, progress=not args.quiet, stop=stop, stop_grace_s=args.stop_grace)
        except DaggerStopped as exc:
            print(f"reflectvlm dagger: {exc}; resume with: {again}", file=sys.stderr)
            return signals.exit_code
        except KeyboardInterrupt:  # the second signal
            print(f"reflectvlm dagger: stopped at once; state in {config.out_dir}/state.json; resume with: {again}",
                  file=sys.stderr)
            return signals.exit_code or 130
        except (QueueUnavailable, DaggerError) as exc:
            print(f"reflectvlm dagger: {exc}", file=sys.stderr)
            print(f"(rerun the same command to resume where it stopped; state in {config.out_dir}/state.json)",
                  file=sys.stderr)
            return 2
    print(summary["table"])
    print(f"\nwrote {config.out_dir}/summary.json, {config.out_dir}/table.md")
    return signals.exit_code


def _dagger_eval(args: argparse.Namespace) -> int:
    from orchestrator.dagger.evaluation import add_evaluation
    from orchestrator.dagger.state import DaggerError
    from orchestrator.settings import WorkerSettings
    from services.common.http import configure_logging
    from services.common.settings import SettingsError, load_settings

    try:
        settings = load_settings(WorkerSettings)
        spec = EvalSpec.from_args(args)
    except (SettingsError, ValueError) as exc:
        raise SystemExit(str(exc)) from exc
    configure_logging(settings.log_level, json_lines=False)
    stop = threading.Event()
    with StopOnSignals(stop, f"stopping. No new episode starts; the running ones finish (cut after "
                             f"{args.stop_grace:g} s) and the finished ones are recorded. Ctrl-C again cuts now "
                             "(the finished episodes stay in the iteration's eval directory for a rerun).",
                       "cutting the running episodes") as signals:
        try:  # the run's own H and, without --iteration, its last iteration
            summary = add_evaluation(Path(args.run), args.iteration, spec, settings, progress=not args.quiet,
                                     stop=stop, stop_grace_s=args.stop_grace)
        except DaggerError as exc:
            print(f"reflectvlm dagger-eval: {exc}", file=sys.stderr)
            return 2
    print(summary["table"])
    print(f"\nwrote {args.run}/summary.json, {args.run}/table.md")
    if summary["stopped"]:
        print(f"stopped before the end: the same command runs the episodes left "
              f"({same_command('dagger-eval', 'dagger-eval RUN ...')})", file=sys.stderr)
    return signals.exit_code


def _dagger_export(args: argparse.Namespace) -> int:
    from orchestrator.dagger.export import export_run
    from orchestrator.dagger.state import DaggerError

    try:
        done = export_run(Path(args.run), Path(args.out))
    except DaggerError as exc:
        print(f"reflectvlm dagger-export: {exc}", file=sys.stderr)
        return 2
    print(f"exported iterations {', '.join(map(str, done['iterations'])) or 'none'} of {done['from']} to "
          f"{done['out']}: {done['files']} files, {done['bytes'] / 1e6:.1f} MB")
    if done["kept"]:
        print(f"kept iterations {', '.join(map(str, done['kept']))} as the export holds them, with the evaluations "
              "added there")
    return 0


def _dagger_restore(args: argparse.Namespace) -> int:
    from orchestrator.dagger.restore import restore_run
    from orchestrator.dagger.state import DaggerError

    try:
        done = restore_run(Path(args.export), Path(args.out), init=args.init, data=tuple(args.data or ()))
    except DaggerError as exc:
        print(f"reflectvlm dagger-restore: {exc}", file=sys.stderr)
        return 2
    print(f"restored iterations {', '.join(map(str, done['iterations']))} of {args.export} into {done['out']} "
          f"(their {', '.join(done['remade'])} phases are made again on resume); go on with:\n{done['command']}")
    return 0


def _dagger_table(args: argparse.Namespace) -> int:
    from orchestrator.dagger.report import load_run, phase_table, variant_table

    try:
        iterations = [s for run in args.runs for s in load_run(Path(run))]
    except FileNotFoundError as exc:
        raise SystemExit(str(exc)) from exc
    if args.phases:
        table = phase_table(iterations)
    else:
        table = variant_table(iterations, args.metric, paper=args.paper and args.metric == "success")
    if args.out:
        Path(args.out).write_text(table + "\n")
    print(table)
    return 0


def add_dagger_commands(sub) -> None:
    """Add ``worker``, ``dagger``, ``dagger-eval``, ``dagger-export``, ``dagger-restore`` and ``dagger-table`` to
    ``reflectvlm``'s subparsers."""
    wk = sub.add_parser("worker", help="pull DAgger rollout jobs from the Redis queue and run them",
                        formatter_class=DefaultsHelpFormatter)
    wk.add_argument("--queue", help="queue name (default: REFLECTVLM_WORKER_QUEUE, reflectvlm-dagger)")
    wk.add_argument("--redis-url", help="Redis (default: REFLECTVLM_WORKER_REDIS_URL)")
    wk.add_argument("--burst", action="store_true", help="quit once the queue is empty")
    wk.add_argument("--name", help="worker name prefix (default: host.pid)")
    wk.set_defaults(func=_worker)

    dg = sub.add_parser("dagger", help="DAgger post-training with reflection (rollout jobs, fine-tune, evaluate)",
                        formatter_class=DefaultsHelpFormatter)
    DaggerConfig.add_arguments(dg)
    dg.add_argument("--queue", help="queue name (default: REFLECTVLM_WORKER_QUEUE)")
    dg.add_argument("--redis-url", help="Redis of the queue (default: REFLECTVLM_WORKER_REDIS_URL)")
    dg.add_argument("--quiet", action="store_true", help="no progress bars")
    dg.add_argument("--stop-grace", type=float, default=30.0,
                    help="on Ctrl-C or SIGTERM during the evaluate phase, seconds its running episodes may take to "
                         "finish before they are cut at their next step")
    dg.set_defaults(func=_dagger)

    de = sub.add_parser("dagger-eval", help="evaluate finished iterations of a DAgger run again (more modes, tasks "
                                            "or seeds), adding to its table", formatter_class=DefaultsHelpFormatter)
    de.add_argument("run", help="the run directory")
    de.add_argument("--iteration", type=int, action="append",
                    help="iteration to evaluate (repeatable; 0: the run's --init policy; default: the last)")
    EvalSpec.add_arguments(de)
    de.add_argument("--quiet", action="store_true", help="no progress bars")
    de.add_argument("--stop-grace", type=float, default=30.0,
                    help="on Ctrl-C or SIGTERM, seconds the running episodes may take to finish before they are cut "
                         "at their next step; the finished ones are recorded as the iteration's evaluation")
    de.set_defaults(func=_dagger_eval)

    dx = sub.add_parser("dagger-export", help="copy a run's checkpoints and evaluations (not its rollouts or "
                        "datasets) into a directory small enough for git, which dagger-eval and dagger-table take",
                        formatter_class=DefaultsHelpFormatter)
    dx.add_argument("run", help="the run directory")
    dx.add_argument("--out", required=True, help="the export directory, e.g. results/dagger/NAME")
    dx.set_defaults(func=_dagger_export)

    dr = sub.add_parser("dagger-restore", help="make a run directory again from its export, to go on with more "
                        "iterations (the rollouts and datasets are made again from the kept checkpoints)",
                        formatter_class=DefaultsHelpFormatter)
    dr.add_argument("export", help="the export directory (reflectvlm dagger-export's --out)")
    dr.add_argument("--out", required=True, help="the new run directory, e.g. runs/dagger/NAME")
    dr.add_argument("--init", help="where the run's starting checkpoint lies here (default: the path recorded)")
    dr.add_argument("--data", action="append", help="where the run's expert data lies here, every --data of the "
                    "run in order (default: the paths recorded)")
    dr.set_defaults(func=_dagger_restore)

    dt = sub.add_parser("dagger-table", help="the paper's Table 1 from one or more DAgger run directories",
                        formatter_class=DefaultsHelpFormatter)
    dt.add_argument("runs", nargs="+", help="run directories (e.g. one trained with, one without reflect data)")
    dt.add_argument("--metric", choices=list(TABLE_METRICS), default="success",
                    help="what a cell shows: success %% on the evaluation, or the %% of steps whose action the "
                         "simulator refused")
    dt.add_argument("--paper", action=argparse.BooleanOptionalAction, default=True,
                    help="under each of the paper's variants, the paper's row (success only)")
    dt.add_argument("--phases", action="store_true",
                    help="instead of Table 1, the wall time of each phase of each iteration (rollouts, training, "
                         "evaluation), to plan a run")
    dt.add_argument("--out", help="also write the markdown table here")
    dt.set_defaults(func=_dagger_table)
