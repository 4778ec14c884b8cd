"""``reflectvlm dagger-export``: what a run's results stand on (its state, summaries,
checkpoints and evaluation episodes, not its rollouts and datasets), copied into a
directory small enough to keep in git, which ``dagger-eval`` and ``dagger-table`` take."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

from .report import SUMMARY_FILE, TABLE_FILE, write_run_summary
from .state import PHASES, STATE_FILE, DaggerError, DaggerState, loop_running, read_run_state, state_lock, timestamp


def export_run(run_dir: Path, out_dir: Path) -> dict:
    """Copy what a run's results stand on into ``out_dir`` (``reflectvlm dagger-export``):
    ``state.json``, the summaries and, for every finished iteration, its checkpoint
    (without the trainer's resume state) and its evaluation episodes. About 2 MB an
    iteration with the shipped model's size, against hundreds for the rollouts and
    datasets, which are left out. The export is a run directory that ``dagger-eval``
    adds evaluations to (episodes already there are not run again) and that
    ``dagger-table`` reads, so its cells can be checked and completed later, on
    another machine; it cannot be resumed with more iterations. Exporting again into
    an export of the same run (or of the run ``dagger-restore`` made from it) adds the
    iterations it lacks and keeps those it holds as they are, with the evaluations
    added to it there (their checkpoints must be the same weights). Returns what was copied."""
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    state = read_run_state(run_dir)
    if loop_running(state):
        raise DaggerError(f"the DAgger run in {run_dir} is running (pid {state['pid']}); export it once it has "
                          "stopped, so that the copy is of one state")
    if out_dir.resolve() == run_dir.resolve():
        raise DaggerError(f"the export must go to another directory than the run itself ({run_dir})")
    out_dir.mkdir(parents=True, exist_ok=True)
    with state_lock(out_dir):  # a dagger-eval of an earlier export may be recording meanwhile
        return _export_into(run_dir, state, out_dir)


def _export_into(run_dir: Path, state: dict, out_dir: Path) -> dict:
    whole = DaggerState(run_dir / STATE_FILE, state)
    kept = [k for k in sorted(int(k) for k in state["iterations"]) if whole.done(k, PHASES[-1])]  # 0: evaluated
    earlier = _earlier_export(state, out_dir)
    held_records = earlier["iterations"] if earlier else {}  # kept as they are, with their evaluations
    held = sorted(int(k) for k in held_records)
    if earlier:
        _check_same_weights(whole, DaggerState(out_dir / STATE_FILE, earlier), [k for k in held if k in kept])
    added = [k for k in kept if k not in held]
    files: list[Path] = []
    for k in added:
        iteration = Path(f"iter_{k}")
        files.append(iteration / SUMMARY_FILE)
        for part in ("checkpoint", "eval"):
            source = run_dir / iteration / part
            if source.is_dir():  # the checkpoint's own files; resume/ is the trainer's, not the model's
                chosen = source.iterdir() if part == "checkpoint" else source.rglob("*")
                files += [f.relative_to(run_dir) for f in sorted(chosen) if f.is_file()]
    files = [name for name in files if (run_dir / name).is_file()]
    for name in files:
        (out_dir / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(run_dir / name, out_dir / name)
    iterations = {**{str(k): state["iterations"][str(k)] for k in added}, **held_records}
    iterations = dict(sorted(iterations.items(), key=lambda item: int(item[0])))
    exported = (earlier or state).get("exported") or {"from": str(run_dir.resolve())}
    exported = {**exported, "at": timestamp(), "iterations": [int(k) for k in iterations]}
    merged = DaggerState(out_dir / STATE_FILE, {**state, "iterations": iterations, "status": "exported", "pid": None,
                                                "exported": exported})
    merged.save()
    write_run_summary(merged)
    files += [Path(STATE_FILE), Path(SUMMARY_FILE), Path(TABLE_FILE)]
    return {"out": str(out_dir), "from": exported["from"], "iterations": added, "kept": held,
            "files": len(files), "bytes": sum((out_dir / name).stat().st_size for name in files)}


def _earlier_export(state: dict, out_dir: Path) -> dict | None:
    """The state of the export already in ``out_dir``, None when there is none; a
    DaggerError when the directory holds something else."""
    if not (out_dir / STATE_FILE).exists():
        return None
    earlier = read_run_state(out_dir)
    if not earlier.get("exported"):
        raise DaggerError(f"{out_dir} holds a DAgger run, not an export: export to another directory")
    # a run dagger-restore made from this export is that run gone on (its config then names the coin key the
    # original left to its default, so the fingerprints differ)
    restored_from = state.get("restored_from", {}).get("export")
    from_here = restored_from is not None and Path(restored_from).resolve() == out_dir.resolve()
    if earlier.get("fingerprint") != state.get("fingerprint") and not from_here:
        raise DaggerError(f"{out_dir} is an export of another DAgger run ({earlier.get('command', '?')}): export "
                          "to another directory")
    return earlier


def _check_same_weights(run: DaggerState, export: DaggerState, iterations: Sequence[int]) -> None:
    """An iteration both hold must have trained the same weights in both, or the
    export's evaluations would stand beside another checkpoint's."""
    for k in iterations:
        if k == 0:
            continue
        ours, theirs = run.info(k, "train")["model_version"], export.info(k, "train")["model_version"]
        if ours != theirs:
            raise DaggerError(f"iteration {k} of the run trained {ours}, the export's iteration {k} holds {theirs}: "
                              "export this run to another directory")



__all__ = ["export_run"]
