"""The DAgger subcommands of ``reflectvlm`` (``worker``, ``dagger``, ``dagger-eval``, ``dagger-table``),
added to the parser by :func:`add_dagger_commands`. Thin: parse, then call."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _worker(args: argparse.Namespace) -> int:
    from orchestrator.worker import run_worker
    from services.common.settings import SettingsError, WorkerSettings, load_settings

    overrides = {k: v for k, v in (("queue", args.queue), ("redis_url", args.redis_url)) if v}
    try:
        settings = load_settings(WorkerSettings, **overrides)
    except SettingsError as exc:
        raise SystemExit(str(exc)) from exc
    return run_worker(settings, burst=args.burst, name=args.name)


def _dagger(args: argparse.Namespace) -> int:
    from orchestrator.cli import _modes
    from orchestrator.dagger import DaggerConfig, DaggerError, run_dagger
    from orchestrator.jobs import QueueUnavailable
    from services.common.http import configure_logging
    from services.common.settings import SettingsError, WorkerSettings, load_settings

    overrides = {k: v for k, v in (("queue", args.queue), ("redis_url", args.redis_url)) if v}
    try:
        settings = load_settings(WorkerSettings, **overrides)
        config = DaggerConfig(
            out_dir=args.out, iterations=args.iterations, trajectories=args.trajectories, workers=args.workers,
            p=args.p, horizon=args.horizon, init=args.init, data=tuple(args.data or ()), tasks=args.tasks,
            init_seeds=args.init_seeds, max_steps=args.max_steps, image_size=args.image_size,
            reflect_data=not args.no_reflect_data, lora=args.lora, lora_rank=args.lora_rank, epochs=args.epochs,
            batch_size=args.batch_size, lr=args.lr, tower_lr=args.tower_lr, readout_weight=args.readout_weight,
            train_threads=args.train_threads,
            max_examples=args.max_examples, expert_examples=args.expert_examples,
            checkpoint_every=args.checkpoint_every,
            held_out_from=args.held_out_from, eval_examples=args.eval_examples, eval_tasks=args.eval_tasks,
            eval_seeds=args.eval_seeds, eval_modes=tuple(_modes(args.eval_modes)) if args.eval_modes else None,
            eval_max_steps=args.eval_max_steps, eval_concurrency=args.eval_concurrency,
            vlm_url=args.vlm_url, sim_urls=tuple(args.sim_url or ()), dynamics_url=args.dynamics_url,
            dynamics_checkpoint=args.dynamics_checkpoint, seed=args.seed,
            rollout_timeout_s=args.rollout_timeout)
    except (SettingsError, ValueError) as exc:
        raise SystemExit(str(exc)) from exc
    configure_logging(settings.log_level, json_lines=False)
    try:
        summary = run_dagger(config, settings, progress=not args.quiet)
    except (QueueUnavailable, DaggerError) as exc:
        print(f"reflectvlm dagger: {exc}", file=sys.stderr)
        print(f"(rerun the same command to resume where it stopped; state in {config.out_dir}/state.json)",
              file=sys.stderr)
        return 2
    print(summary["table"])
    print(f"\nwrote {config.out_dir}/summary.json, {config.out_dir}/table.md")
    return 0


def _dagger_eval(args: argparse.Namespace) -> int:
    from orchestrator.cli import _modes
    from orchestrator.dagger import DaggerError, EvalSpec, add_evaluation
    from services.common.http import configure_logging
    from services.common.settings import SettingsError, WorkerSettings, load_settings

    try:
        settings = load_settings(WorkerSettings)
        spec = EvalSpec(modes=tuple(_modes(args.modes)), tasks=args.tasks, seeds=args.seeds,
                        max_steps=args.max_steps, concurrency=args.concurrency, threads=args.torch_threads,
                        vlm_url=args.vlm_url, sim_urls=tuple(args.sim_url or ()),
                        dynamics_urls=tuple(args.dynamics_url or ()), dynamics_checkpoint=args.dynamics_checkpoint)
    except (SettingsError, ValueError) as exc:
        raise SystemExit(str(exc)) from exc
    configure_logging(settings.log_level, json_lines=False)
    try:  # the run's own H and, without --iteration, its last iteration
        summary = add_evaluation(Path(args.run), args.iteration, spec, settings, progress=not args.quiet)
    except DaggerError as exc:
        print(f"reflectvlm dagger-eval: {exc}", file=sys.stderr)
        return 2
    print(summary["table"])
    print(f"\nwrote {args.run}/summary.json, {args.run}/table.md")
    return 0


def _dagger_export(args: argparse.Namespace) -> int:
    from orchestrator.dagger import DaggerError, export_run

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


def _dagger_table(args: argparse.Namespace) -> int:
    from orchestrator.dagger import load_run, variant_table

    try:
        iterations = [s for run in args.runs for s in load_run(Path(run))]
    except FileNotFoundError as exc:
        raise SystemExit(str(exc)) from exc
    table = variant_table(iterations, args.metric)
    if args.out:
        Path(args.out).write_text(table + "\n")
    print(table)
    return 0


def add_dagger_commands(sub) -> None:
    """Add ``worker``, ``dagger``, ``dagger-eval`` and ``dagger-table`` to ``reflectvlm``'s subparsers."""
    wk = sub.add_parser("worker", help="pull DAgger rollout jobs from the Redis queue and run them")
    wk.add_argument("--queue", help="queue name (default: REFLECTVLM_WORKER_QUEUE, reflectvlm-dagger)")
    wk.add_argument("--redis-url", help="Redis (default: REFLECTVLM_WORKER_REDIS_URL)")
    wk.add_argument("--burst", action="store_true", help="quit once the queue is empty")
    wk.add_argument("--name", help="worker name prefix (default: host.pid)")
    wk.set_defaults(func=_worker)

    dg = sub.add_parser("dagger", help="DAgger post-training with reflection (rollout jobs, fine-tune, evaluate)")
    dg.add_argument("--out", required=True, help="run directory, e.g. runs/dagger/NAME (a rerun resumes it)")
    dg.add_argument("--iterations", type=int, default=1, help="DAgger iterations K")
    dg.add_argument("--trajectories", type=int, default=100, help="rollout jobs N per iteration")
    dg.add_argument("--workers", type=int, default=1, help="local worker processes to start (0: external workers)")
    dg.add_argument("--p", type=float, default=0.5, help="probability of executing the learner's action")
    dg.add_argument("--horizon", type=int, default=5, help="reflection horizon H (relabelling and reflect-sim)")
    dg.add_argument("--init", default="models/vlm-default", help="checkpoint of iteration 1's policy")
    dg.add_argument("--data", action="append", help="expert data (collect output dirs) in every training set")
    dg.add_argument("--tasks", default="seeds:0-899", help="boards the rollouts use (training seeds only)")
    dg.add_argument("--init-seeds", type=int, default=5, help="init seeds 0..N-1 a rollout picks from")
    dg.add_argument("--max-steps", type=int, default=50, help="step limit of a rollout")
    dg.add_argument("--image-size", type=int, default=224)
    dg.add_argument("--no-reflect-data", action="store_true", help="train without the reflect examples")
    dg.add_argument("--lora", action="store_true", help="fine-tune LoRA adapters instead of all weights")
    dg.add_argument("--lora-rank", type=int, default=16)
    dg.add_argument("--epochs", type=float, default=1.0)
    dg.add_argument("--batch-size", type=int, default=16)
    dg.add_argument("--lr", type=float, default=1e-4)
    dg.add_argument("--tower-lr", type=float, help="the vision tower's own learning rate (default: --lr)")
    dg.add_argument("--readout-weight", type=float, default=0.0,
                    help="weight of the colour-list read-out's auxiliary loss (as train-vlm's)")
    dg.add_argument("--train-threads", type=int, default=1, help="torch threads of training and evaluation")
    dg.add_argument("--max-examples", type=int, default=0, help="subsample each training set (0: all)")
    dg.add_argument("--expert-examples", type=int, default=0,
                    help="expert examples drawn into each round's training set beside all DAgger samples (0: all)")
    dg.add_argument("--checkpoint-every", type=int, default=200, help="training steps between resume points")
    dg.add_argument("--held-out-from", type=int, default=900, help="task seeds >= this are held out of training")
    dg.add_argument("--eval-examples", type=int, default=500, help="held-out propose states scored after training")
    dg.add_argument("--eval-tasks", type=int, default=10, help="evaluate on the first N tasks of eval100 (0: none)")
    dg.add_argument("--eval-seeds", type=int, default=1, help="seed runs of the evaluation (1..5)")
    dg.add_argument("--eval-modes", action="append",
                    help="test modes (default: propose,reflect-sim; propose with --no-reflect-data)")
    dg.add_argument("--eval-max-steps", type=int, default=50)
    dg.add_argument("--eval-concurrency", type=int, default=1)
    dg.add_argument("--vlm-url", help="a vlm_server to reload with each new checkpoint (and evaluate through)")
    dg.add_argument("--sim-url", action="append", help="sim worker URL(s) for evaluation and local workers")
    dg.add_argument("--dynamics-url", help="a dynamics_server for the reflect-diffusion evaluation "
                                           "(default: the dynamics checkpoint in process)")
    dg.add_argument("--dynamics-checkpoint", help="dynamics checkpoint for an in-process reflect-diffusion "
                                                  "evaluation (default: REFLECTVLM_DYN_CHECKPOINT)")
    dg.add_argument("--queue", help="queue name (default: REFLECTVLM_WORKER_QUEUE)")
    dg.add_argument("--redis-url", help="Redis of the queue (default: REFLECTVLM_WORKER_REDIS_URL)")
    dg.add_argument("--rollout-timeout", type=float, default=0.0, help="seconds to wait for rollouts (0: no limit)")
    dg.add_argument("--seed", type=int, default=0)
    dg.add_argument("--quiet", action="store_true", help="no progress bars")
    dg.set_defaults(func=_dagger)

    de = sub.add_parser("dagger-eval", help="evaluate finished iterations of a DAgger run again (more modes, tasks "
                                            "or seeds), adding to its table")
    de.add_argument("run", help="the run directory")
    de.add_argument("--iteration", type=int, action="append",
                    help="iteration to evaluate (repeatable; 0: the run's --init policy; default: the last)")
    de.add_argument("--modes", action="append", required=True, help="test modes, e.g. reflect-diffusion")
    de.add_argument("--tasks", type=int, default=100, help="the first N tasks of eval100")
    de.add_argument("--seeds", type=int, default=1, help="seed runs (1..5)")
    de.add_argument("--max-steps", type=int, default=50)
    de.add_argument("--concurrency", type=int, default=1, help="episodes at a time")
    de.add_argument("--torch-threads", type=int, default=1, help="torch threads of an in-process VLM")
    de.add_argument("--vlm-url", help="a vlm_server to evaluate through (reloaded with each iteration's checkpoint)")
    de.add_argument("--sim-url", action="append", help="sim worker URL(s) (default: the simulator in process)")
    de.add_argument("--dynamics-url", action="append",
                    help="dynamics server URL(s) for reflect-diffusion (default: the dynamics checkpoint in process)")
    de.add_argument("--dynamics-checkpoint", help="dynamics checkpoint in process (default: REFLECTVLM_DYN_CHECKPOINT)")
    de.add_argument("--quiet", action="store_true", help="no progress bars")
    de.set_defaults(func=_dagger_eval)

    dx = sub.add_parser("dagger-export", help="copy a run's checkpoints and evaluations (not its rollouts or "
                        "datasets) into a directory small enough for git, which dagger-eval and dagger-table take")
    dx.add_argument("run", help="the run directory")
    dx.add_argument("--out", required=True, help="the export directory, e.g. results/dagger/NAME")
    dx.set_defaults(func=_dagger_export)

    dt = sub.add_parser("dagger-table", help="the paper's Table 1 from one or more DAgger run directories")
    dt.add_argument("runs", nargs="+", help="run directories (e.g. one trained with, one without reflect data)")
    dt.add_argument("--metric", choices=["success", "refused"], default="success",
                    help="what a cell shows: success %% on the evaluation, or the %% of steps whose action the "
                         "simulator refused")
    dt.add_argument("--out", help="also write the markdown table here")
    dt.set_defaults(func=_dagger_table)
