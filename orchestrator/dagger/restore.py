"""``reflectvlm dagger-restore``: a run directory made again from its export, so that
the run goes on with more iterations where the original directory is gone (a fresh
machine or session: an export keeps the checkpoints and evaluations, not the
rollouts and datasets that the next round's training aggregates).

The restored run keeps every iteration's training, reload and evaluation as the
export recorded them (the checkpoints copied in), and leaves out their enqueue,
rollout and aggregate phases, so that ``reflectvlm dagger`` with the restored
command makes them again before its next iteration: the same jobs (they follow from
the config and the iteration), rolled out by the same checkpoints (the init for
iteration 1, the export's iteration k-1 for k), relabelled by the expert. What the
export recorded of them is kept under ``restored.recorded`` beside what the loop
measures again, and the loop logs where the two differ (near-ties in the policy's
scores can break another way on another CPU)."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path
from typing import Any

from .config import DaggerConfig
from .report import RESTORE_COMPARED, write_iteration_summary, write_run_summary
from .state import STATE_FILE, DaggerError, DaggerState, read_run_state, timestamp

REMADE_PHASES = ("enqueue", "rollouts", "aggregate")  # made again by the loop on resume


def config_of(record: dict, **changes: Any) -> DaggerConfig:
    """The :class:`DaggerConfig` a ``state.json`` recorded, with ``changes``."""
    names = {f.name for f in dataclasses.fields(DaggerConfig)}
    values = {k: tuple(v) if isinstance(v, list) else v for k, v in record.items() if k in names}
    return DaggerConfig(**{**values, **changes})


def restore_run(export_dir: Path, out_dir: Path, init: str | None = None, data: tuple[str, ...] = ()) -> dict:
    """Make ``out_dir`` a run directory from the export in ``export_dir``; ``init`` and
    ``data`` point the run at its starting checkpoint and expert data where they lie
    on this machine (default: the paths the export recorded). Returns what was
    restored and the command that goes on."""
    export_dir, out_dir = Path(export_dir), Path(out_dir).resolve()
    state = read_run_state(export_dir)
    if not state.get("exported"):
        raise DaggerError(f"{export_dir} is a DAgger run, not an export (reflectvlm dagger-export makes one): resume "
                          "the run itself with its own command")
    if (out_dir / STATE_FILE).exists():
        raise DaggerError(f"{out_dir} holds a DAgger run already: restore into a new directory")
    # the coins of the rollouts made again must fall as the export's did (they are seeded by the run's key)
    changes: dict[str, Any] = {"out_dir": str(out_dir),
                               "coin_key": state["config"].get("coin_key") or state["run_key"]}
    if init:
        changes["init"] = init
    if data:
        changes["data"] = tuple(data)
    try:
        config = config_of(state["config"], **changes)
    except ValueError as exc:  # a path the export recorded is not on this machine
        raise DaggerError(f"{exc}; give where it lies here with --init / --data") from None
    iterations = {k: v for k, v in state["iterations"].items() if int(k) >= 1}
    if not iterations:
        raise DaggerError(f"{export_dir} holds no trained iteration to go on from")
    _check_start(state, config)
    moved = _mover(state["exported"]["from"], str(out_dir))
    restored: dict[str, dict] = {k: v for k, v in state["iterations"].items() if int(k) < 1}  # iteration 0's eval
    for k, iteration in sorted(iterations.items(), key=lambda item: int(item[0])):
        phases = iteration["phases"]
        recorded = {"rollouts": {f: phases["rollouts"].get(f) for f in RESTORE_COMPARED["rollouts"]},
                    "dataset": {f: phases["aggregate"]["dataset"].get(f) for f in RESTORE_COMPARED["dataset"]},
                    "policy_version": phases["enqueue"]["policy_version"],
                    "rollouts_wall_s": phases["rollouts"].get("wall_s")}
        kept = {name: moved(info) for name, info in phases.items() if name not in REMADE_PHASES}
        restored[k] = {**{f: moved(v) for f, v in iteration.items() if f != "phases"}, "phases": kept,
                       "restored": {"from": str(export_dir.resolve()), "recorded": recorded}}
        for part in ("checkpoint", "eval"):
            source = export_dir / f"iter_{k}" / part
            if source.is_dir():
                shutil.copytree(source, out_dir / f"iter_{k}" / part)
    last = max(int(k) for k in iterations)
    go_on = dataclasses.replace(config, iterations=max(config.iterations, last + 1))
    data_ = {**{f: v for f, v in state.items() if f != "exported"}, "iterations": restored,
             "fingerprint": config.fingerprint(), "config": config.to_json(), "run": config.name,
             "run_key": config.run_key, "command": config.command(), "status": "restored", "pid": None,
             "restored_from": {"export": str(export_dir.resolve()), "at": timestamp(),
                               "exported_from": state["exported"]["from"]}}
    new = DaggerState(out_dir / STATE_FILE, data_)
    new.save()
    for k in iterations:
        write_iteration_summary(new, int(k))  # dagger-table reads the restored run before the loop runs again
    write_run_summary(new)
    return {"out": str(out_dir), "iterations": sorted(int(k) for k in iterations), "command": go_on.command(),
            "remade": list(REMADE_PHASES)}


def _check_start(state: dict, config: DaggerConfig) -> None:
    """Iteration 1 must roll out the checkpoint the run started from, or every round
    made again would stand on another policy."""
    from services.vlm_server.model import checkpoint_version

    first = state["iterations"].get("1", {}).get("phases", {}).get("enqueue")
    if first is None:
        return
    version = checkpoint_version(Path(config.init))
    if version != first["policy_version"]:
        raise DaggerError(f"--init {config.init} is {version}, the run started from {first['policy_version']} "
                          f"({first['policy']}): give the checkpoint it started from with --init")


def _mover(old: str, new: str):
    """Rewrite the old run directory's paths in a recorded value to the new one's."""
    def moved(value: Any) -> Any:
        if isinstance(value, str):
            return new + value[len(old):] if value == old or value.startswith(old + "/") else value
        if isinstance(value, dict):
            return {k: moved(v) for k, v in value.items()}
        if isinstance(value, list):
            return [moved(v) for v in value]
        return value
    return moved


__all__ = ["config_of", "restore_run"]
