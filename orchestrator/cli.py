"""``reflectvlm``: serve a service, or run a batch evaluation. Thin: parse, then call."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path



# service name -> (settings class in services.common.settings, app module, its app factory)
SERVICE_APPS = {
    "sim-worker": ("SimWorkerSettings", "services.sim_worker.app", "create_sim_app"),
    "vlm-server": ("VLMServerSettings", "services.vlm_server.app", "create_vlm_app"),
    "orchestrator": ("OrchestratorSettings", "orchestrator.api", "create_orchestrator_app"),
}
SERVICES = tuple(SERVICE_APPS)


def _serve(args: argparse.Namespace) -> int:
    import importlib

    from services.common import settings as settings_module
    from services.common.http import configure_logging, run_server

    settings_name, module, factory = SERVICE_APPS[args.service]
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("workers", args.workers)) if v}
    settings = settings_module.load_settings(getattr(settings_module, settings_name), **overrides)
    configure_logging(settings.log_level)
    if settings.workers > 1:  # each worker process builds its app from the environment
        run_server(f"{module}:app_from_env", settings, factory=True)
    else:
        run_server(getattr(importlib.import_module(module), factory)(settings), settings)
    return 0


def _up(args: argparse.Namespace) -> int:
    from orchestrator.up import DEFAULT_LOG_DIR, Stack, run_up

    try:
        stack = Stack(sim_workers=args.sim_workers, host=args.host, port_base=args.port_base,
                      redis_url=args.redis_url, vlm=not args.no_vlm, dynamics=args.dynamics,
                      orchestrator_workers=args.workers, vlm_checkpoint=args.checkpoint,
                      log_dir=Path(args.log_dir) if args.log_dir else DEFAULT_LOG_DIR, ready_timeout=args.timeout)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    return run_up(stack)


def _modes(values: list[str]) -> list[str]:
    from orchestrator.planners import PLANNERS

    modes = [m.strip() for v in values for m in v.split(",") if m.strip()]
    unknown = [m for m in modes if m not in PLANNERS]
    if unknown:
        raise SystemExit(f"unknown mode(s) {', '.join(unknown)}; registered modes: {', '.join(sorted(PLANNERS))}")
    return modes


def _eval(args: argparse.Namespace) -> int:
    from orchestrator.clients import HttpPolicyClient, HttpSimClient
    from orchestrator.evaluate import evaluate, markdown_table
    from orchestrator.planners import PLANNERS, create_planner
    from orchestrator.processes import start_service
    from services.sim_worker.assembly.tasksets import EVAL_INIT_SEEDS, task_set

    modes = _modes(args.mode)
    try:
        seeds = task_set(args.tasks)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    if args.limit:
        seeds = seeds[: args.limit]
    if not 1 <= args.seeds <= len(EVAL_INIT_SEEDS):
        raise SystemExit(f"--seeds must be 1..{len(EVAL_INIT_SEEDS)}, got {args.seeds}")
    init_seeds = list(EVAL_INIT_SEEDS[: args.seeds])
    needs = set().union(*(PLANNERS[m].needs for m in modes))
    out = Path(args.out)
    started, closers = [], []
    try:
        # every episode runs in the simulator, whatever plans it
        if args.in_process:
            from services.sim_worker.simulator import Simulator

            shared = Simulator()
            closers.append(shared.close)
            make_sim = lambda: shared  # noqa: E731
        else:
            urls = list(args.sim_url or [])
            if not urls:
                count = args.sim_workers or args.concurrency
                print(f"starting {count} local sim worker(s) ...", file=sys.stderr)
                started += [start_service("sim-worker", log_dir=out / "logs") for _ in range(count)]
                urls = [p.url for p in started]
            make_sim = lambda: HttpSimClient(urls)  # noqa: E731
        make_policy = lambda: None  # noqa: E731
        vlm_urls = list(args.vlm_url or [])
        if "policy" in needs or ("zero_shot" in needs and not args.zero_shot_url):
            if args.in_process and "policy" in needs:
                import torch

                from services.vlm_server.service import LocalPolicy

                torch.set_num_threads(args.torch_threads)
                local_policy = LocalPolicy.load(args.checkpoint or _default_checkpoint())
                make_policy = lambda: local_policy  # noqa: E731
            if not vlm_urls and (not args.in_process or "zero_shot" in needs):
                env = {"REFLECTVLM_VLM_TORCH_THREADS": str(args.torch_threads)}
                if args.checkpoint:
                    env["REFLECTVLM_VLM_CHECKPOINT"] = args.checkpoint
                print("starting a local VLM server ...", file=sys.stderr)
                vlm = start_service("vlm-server", log_dir=out / "logs", extra_env=env, timeout=300)
                started.append(vlm)
                vlm_urls = [vlm.url]
            if vlm_urls and not (args.in_process and "policy" in needs):
                make_policy = lambda: HttpPolicyClient(vlm_urls)  # noqa: E731
        zero_shot = None
        if "zero_shot" in needs:
            from orchestrator.planners.zero_shot import ZeroShotSettings
            from services.common.settings import load_settings

            base_url = args.zero_shot_url or f"{vlm_urls[0]}/v1"
            zero_shot = load_settings(ZeroShotSettings, base_url=base_url)

        def make_planner(mode: str):
            return create_planner(mode, sim=make_sim(), policy=make_policy(), horizon=args.horizon,
                                  iterations=args.mcts_iterations, zero_shot=zero_shot, seed=0)

        summary = evaluate(modes, seeds, init_seeds, make_planner, make_sim, out, concurrency=args.concurrency,
                           max_steps=args.max_steps, progress=not args.quiet, filmstrips=args.filmstrips)
    finally:
        for proc in reversed(started):
            proc.stop()
        for close in closers:
            close()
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
    return 0


def _default_checkpoint() -> str:
    from services.common.settings import VLMServerSettings, load_settings

    return load_settings(VLMServerSettings).checkpoint


def _collect(args: argparse.Namespace) -> int:
    from orchestrator.collect import LLAVA_FILE, MANIFEST_FILE, CollectRequest, collect

    try:
        request = CollectRequest(out_dir=Path(args.out), tasks=args.tasks, inits=args.inits, limit=args.limit,
                                 workers=args.workers, horizon=args.horizon, image_size=args.image_size,
                                 max_steps=args.max_steps, policy=args.policy, sim_urls=tuple(args.sim_url or ()))
        manifest = collect(request, progress=not args.quiet)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    run = manifest["run"]
    print(f"collected {run['episodes_new']} new episode(s), {run['steps_new']} steps in {run['wall_s']:.1f} s "
          f"({run['steps_per_s']:.2f} steps/s); skipped {manifest['episodes_skipped']} already complete")
    print(f"dataset: {manifest['episodes']} episodes, {manifest['steps']} steps, "
          f"{manifest['examples']['propose']} propose + {manifest['examples']['reflect']} reflect examples")
    for case in run["failures"]:
        print(f"  failed: task {case['task']} init_seed {case['init_seed']}: {case['reason']}")
    out = Path(args.out)
    print(f"wrote {out / LLAVA_FILE}, {out / MANIFEST_FILE}")
    return 1 if run["failures"] else 0


def _spec(values: list[str]) -> dict:
    """--spec key=value pairs for TinyLlavaSpec (integers)."""
    spec = {}
    for item in values or []:
        key, sep, value = item.partition("=")
        if not sep or not value.isdigit():
            raise SystemExit(f"--spec expects key=integer (e.g. text_hidden=160), got {item!r}")
        spec[key] = int(value)
    return spec


def _train_vlm(args: argparse.Namespace) -> int:
    from services.vlm_server.train import TrainConfig, train

    config = TrainConfig(data=args.data, out=args.out, init=args.init, lora=args.lora, lora_rank=args.lora_rank,
                         epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, held_out_from=args.held_out_from,
                         eval_examples=args.eval_states, seed=args.seed, threads=args.threads,
                         max_examples=args.max_examples, spec=_spec(args.spec),
                         checkpoint_every=args.checkpoint_every)
    record = train(config, progress=not args.quiet)
    print(json.dumps({k: record[k] for k in ("steps", "final_loss", "train_seconds", "held_out", "model_version")},
                     indent=2))
    return 0


def _eval_vlm(args: argparse.Namespace) -> int:
    import torch

    from services.vlm_server.model import VLMPolicy
    from services.vlm_server.train import evaluate_accuracy, load_examples

    torch.set_num_threads(args.threads)
    examples = [e for e in load_examples(args.data) if e.kind == args.kind and e.task >= args.held_out_from]
    metrics = evaluate_accuracy(VLMPolicy.load(args.checkpoint), examples[: args.states], progress=not args.quiet)
    print(json.dumps(metrics, indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="reflectvlm", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    serve = sub.add_parser("serve", help="run one service")
    serve.add_argument("service", choices=SERVICES)
    serve.add_argument("--host", help="address to bind (default from settings: 127.0.0.1)")
    serve.add_argument("--port", type=int, help="port (default from settings)")
    serve.add_argument("--workers", type=int, help="uvicorn worker processes")
    serve.set_defaults(func=_serve)

    up = sub.add_parser("up", help="start Redis (if none answers), sim workers, the VLM server and the API")
    up.add_argument("--sim-workers", type=int, default=1, help="sim worker processes")
    up.add_argument("--workers", type=int, default=1, help="uvicorn worker processes of the orchestrator API")
    up.add_argument("--host", default="127.0.0.1", help="address every service binds")
    up.add_argument("--port-base", type=int, help="orchestrator B, sim B+1, VLM B+2, dynamics B+3, more sims B+4.. "
                                                  "(default: the services' settings, 8000-8003)")
    up.add_argument("--redis-url",
                    help="Redis to use, started here if none answers (default: REFLECTVLM_ORCH_REDIS_URL)")
    up.add_argument("--checkpoint", help="VLM checkpoint directory (default: REFLECTVLM_VLM_CHECKPOINT)")
    up.add_argument("--no-vlm", action="store_true", help="no VLM server (expert and random modes only)")
    up.add_argument("--dynamics", action="store_true", help="also start the dynamics server (reflect-diffusion)")
    up.add_argument("--log-dir", help="where each child's log goes (default: runs/up/logs in the repository)")
    up.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for every /readyz")
    up.set_defaults(func=_up)

    ev = sub.add_parser("eval", help="batch evaluation of one or more modes")
    ev.add_argument("--mode", action="append", required=True, help="planner mode(s); repeat or comma-separate")
    ev.add_argument("--tasks", default="eval100", help="task set: eval100, eval<N>, train, seeds:<a>-<b>")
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
    ev.add_argument("--zero-shot-url", help="OpenAI-compatible base URL for mode zero-shot (default: our VLM server)")
    ev.add_argument("--horizon", type=int, default=5, help="reflection horizon H")
    ev.add_argument("--mcts-iterations", type=int, default=50)
    ev.add_argument("--torch-threads", type=int, default=1, help="torch threads of the VLM (in process or started)")
    ev.add_argument("--filmstrips", type=int, default=3, help="keep frames and draw filmstrips for the first N tasks")
    ev.add_argument("--max-steps", type=int, default=50)
    ev.add_argument("--quiet", action="store_true", help="no progress bar")
    ev.set_defaults(func=_eval)

    co = sub.add_parser("collect", help="roll out the expert and build the LLaVA training set")
    co.add_argument("--tasks", default="train", help="task set: train, eval<N>, seeds:<a>-<b>")
    co.add_argument("--inits", type=int, default=5, help="init seeds 0..N-1 per task")
    co.add_argument("--workers", type=int, default=2, help="worker processes, one simulator each")
    co.add_argument("--out", required=True, help="output directory (a rerun skips finished episodes)")
    co.add_argument("--horizon", type=int, default=5, help="reflection horizon H (plan length, future frame t+H)")
    co.add_argument("--image-size", type=int, default=224, help="square frame side in pixels")
    co.add_argument("--sim-url", action="append", help="sim worker URL(s); default: a simulator in each worker")
    co.add_argument("--limit", type=int, default=0, help="only the first N tasks of the set")
    co.add_argument("--policy", default="expert", choices=["expert"], help="policy that acts")
    co.add_argument("--max-steps", type=int, default=50)
    co.add_argument("--quiet", action="store_true", help="no progress bar")
    co.set_defaults(func=_collect)

    tr = sub.add_parser("train-vlm", help="behaviour cloning of the VLM on collected LLaVA-format data")
    tr.add_argument("--data", action="append", required=True, help="collect output dir(s) holding llava.json")
    tr.add_argument("--out", required=True, help="checkpoint directory to write (save_pretrained)")
    tr.add_argument("--init", help="start from this checkpoint directory (default: build the embedded model)")
    tr.add_argument("--lora", action="store_true", help="train LoRA adapters instead of all weights")
    tr.add_argument("--lora-rank", type=int, default=16)
    tr.add_argument("--epochs", type=float, default=1.0)
    tr.add_argument("--batch-size", type=int, default=16)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--held-out-from", type=int, default=900, help="task seeds >= this are held out")
    tr.add_argument("--eval-states", type=int, default=2000, help="held-out propose states scored at the end")
    tr.add_argument("--max-examples", type=int, default=0, help="subsample the training set (0: all)")
    tr.add_argument("--spec", action="append", help="embedded model size, key=value (TinyLlavaSpec fields)")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=2, help="torch threads")
    tr.add_argument("--checkpoint-every", type=int, default=200,
                    help="steps between resume points in OUT/resume (a rerun with the same arguments continues)")
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_train_vlm)

    ev_vlm = sub.add_parser("eval-vlm", help="next-action accuracy of a checkpoint against the expert")
    ev_vlm.add_argument("--checkpoint", required=True)
    ev_vlm.add_argument("--data", action="append", required=True)
    ev_vlm.add_argument("--states", type=int, default=2000)
    ev_vlm.add_argument("--kind", choices=("propose", "reflect"), default="propose")
    ev_vlm.add_argument("--held-out-from", type=int, default=900)
    ev_vlm.add_argument("--threads", type=int, default=2)
    ev_vlm.add_argument("--quiet", action="store_true")
    ev_vlm.set_defaults(func=_eval_vlm)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
