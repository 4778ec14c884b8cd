"""``reflectvlm serve`` (one service) and ``reflectvlm up`` (the whole stack, without Docker)."""

from __future__ import annotations

import argparse
from pathlib import Path

SERVICE_APPS = {
    "sim-worker": ("services.common.settings.SimWorkerSettings", "services.sim_worker.app", "create_sim_app"),
    "vlm-server": ("services.common.settings.VLMServerSettings", "services.vlm_server.app", "create_vlm_app"),
    "dynamics-server": ("services.common.settings.DynamicsServerSettings", "services.dynamics_server.app",
                        "create_dynamics_app"),
    "orchestrator": ("orchestrator.settings.OrchestratorSettings", "orchestrator.api", "create_orchestrator_app"),
}
SERVICES = tuple(SERVICE_APPS)


def service_settings(service: str) -> type:
    """The settings class of a service ``reflectvlm serve`` runs."""
    import importlib

    module, name = SERVICE_APPS[service][0].rsplit(".", 1)
    return getattr(importlib.import_module(module), name)


def _serve(args: argparse.Namespace) -> int:
    import importlib

    from services.common.http import configure_logging, run_server
    from services.common.settings import load_settings

    _, module, factory = SERVICE_APPS[args.service]
    overrides = {k: v for k, v in (("host", args.host), ("port", args.port), ("workers", args.workers)) if v}
    settings = load_settings(service_settings(args.service), **overrides)
    configure_logging(settings.log_level)
    if settings.workers > 1:  # each worker process builds its app from the environment
        run_server(f"{module}:app_from_env", settings, factory=True)
    else:
        run_server(getattr(importlib.import_module(module), factory)(settings), settings)
    return 0


def _up(args: argparse.Namespace) -> int:
    from ..up import DEFAULT_LOG_DIR, Stack, run_up

    try:
        stack = Stack(sim_workers=args.sim_workers, host=args.host, port_base=args.port_base,
                      redis_url=args.redis_url, vlm=not args.no_vlm, dynamics=args.dynamics,
                      orchestrator_workers=args.workers, dagger_workers=args.dagger_workers,
                      vlm_checkpoint=args.checkpoint,
                      log_dir=Path(args.log_dir) if args.log_dir else DEFAULT_LOG_DIR, ready_timeout=args.timeout)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    return run_up(stack)


def _view(args: argparse.Namespace) -> int:
    import sys

    import uvicorn

    from ..viewer.app import create_viewer_app
    from ..viewer.catalog import NotARunDirectory

    try:
        app = create_viewer_app(Path(args.run_dir))
    except NotARunDirectory as exc:
        print(f"reflectvlm view: {exc}", file=sys.stderr)
        return 2
    print(f"viewing {args.run_dir} at http://{args.host}:{args.port}/ui (Ctrl-C stops)", flush=True)
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning")
    return 0


def add_commands(sub) -> None:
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
    up.add_argument("--dagger-workers", type=int, default=0,
                    help="also start this many DAgger rollout workers (reflectvlm worker) on the stack's Redis")
    up.add_argument("--log-dir", help="where each child's log goes (default: runs/up/logs in the repository)")
    up.add_argument("--timeout", type=float, default=180.0, help="seconds to wait for every /readyz")
    up.set_defaults(func=_up)

    view = sub.add_parser("view", help="the episode viewer's pages over run directories (reflectvlm eval --out DIR), "
                                       "no other service needed")
    view.add_argument("run_dir", help="a run directory, or a folder holding run directories")
    view.add_argument("--host", default="127.0.0.1", help="address to bind")
    view.add_argument("--port", type=int, default=8010, help="port")
    view.set_defaults(func=_view)
