"""``reflectvlm collect-reflections``: counterfactual reflection examples (the policy's own
plans from its K best first actions, imagined in the simulator) at states of a collected
dataset; see :mod:`orchestrator.data.reflections`."""

from __future__ import annotations

import argparse
import shlex
import threading
from pathlib import Path

from ..planners.vlm import DEFAULT_HORIZON
from .common import StopOnSignals, same_command


def _collect_reflections(args: argparse.Namespace) -> int:
    from services.vlm_server.model import checkpoint_version

    from ..data.reflections import LLAVA_FILE, MANIFEST_FILE, ReflectionRequest, collect_reflections
    from ..roles import Roles, RoleSources, default_checkpoint

    try:
        request = ReflectionRequest(source=Path(args.source), out_dir=Path(args.out), states=args.states,
                                    candidates=args.candidates, horizon=args.horizon, seed=args.seed,
                                    keep_right=args.keep_right, propose=args.propose)
    except ValueError as exc:
        raise SystemExit(str(exc)) from exc
    roles = Roles(RoleSources(checkpoint=args.checkpoint, torch_threads=args.torch_threads))
    stop = threading.Event()
    rerun = same_command("collect-reflections", shlex.join(["reflectvlm", "collect-reflections", "..."]))
    try:
        with StopOnSignals(stop, "stopping after the current episode's states (their units are kept)",
                           "cutting now (a cut state leaves no unit; a rerun writes it)") as signals:
            try:
                manifest = collect_reflections(request, roles.sim(), roles.policy(),
                                               checkpoint_version(Path(args.checkpoint or default_checkpoint())),
                                               progress=not args.quiet, stop=stop)
            except KeyboardInterrupt:
                print(f"cut; resume with: {rerun}  (written states are skipped)")
                return signals.exit_code
    finally:
        roles.close()
    run = manifest["run"]
    print(f"{run['states_new']} new state(s) in {run['wall_s']:.1f} s; dataset: {manifest['states']} states, "
          f"{manifest['examples']} reflect examples ({manifest['first_right']} with a right first action), "
          f"{manifest['propose_examples']} propose examples ({manifest['propose_first_right']} where the policy "
          "was right)")
    print(f"wrote {Path(args.out) / LLAVA_FILE}, {Path(args.out) / MANIFEST_FILE}")
    if run["stopped"]:
        print(f"stopped; resume with: {rerun}  (written states are skipped)")
    return signals.exit_code


def add_commands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("collect-reflections", help="counterfactual reflection examples at a dataset's states",
                       description=__doc__)
    p.add_argument("--source", required=True,
                   help="a collected dataset directory (reflectvlm collect or DAgger) or an evaluation run directory "
                   "(reflectvlm eval --out: the closed loop's own states, labelled by the expert in the replay)")
    p.add_argument("--out", required=True, help="output directory (a rerun skips the states already written)")
    p.add_argument("--checkpoint", help="the VLM whose plans are imagined (default: the VLM server settings')")
    p.add_argument("--states", type=int, default=1000, help="states of the source used, drawn with --seed")
    p.add_argument("--candidates", type=int, default=3, help="first actions per state: the policy's best ones")
    p.add_argument("--horizon", type=int, default=DEFAULT_HORIZON, help="plan length H, as reflect-sim's")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--keep-right", type=float, default=1.0,
                   help="share of the states whose best first action is right that are kept (hard examples: less)")
    p.add_argument("--propose", action="store_true",
                   help="also a propose example labelled with the expert's action at every chosen state (DAgger at "
                   "those states), kept or not for reflection")
    p.add_argument("--torch-threads", type=int, default=1)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_collect_reflections)
