"""Resume points of long training runs: tensors as safetensors, the rest as JSON,
written beside and renamed so a crash mid-write leaves the previous point. Never
pickle. Used by the VLM and the dynamics trainers."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch

OPTIMIZER_PREFIX = "opt."


class TrainingStopped(Exception):
    """A trainer asked to stop (its ``stop`` event set: Ctrl-C, SIGTERM, DAgger stopping)
    finished its current optimizer step, wrote a resume point at ``resume`` and
    stopped: ``step`` of ``total`` steps done (of ``phase``, where the trainer has
    phases). A rerun with the same arguments continues from there exactly."""

    def __init__(self, step: int, total: int, resume: Path, phase: str = "") -> None:
        self.step, self.total, self.resume, self.phase = step, total, Path(resume), phase
        of = f" (phase {phase})" if phase else ""
        super().__init__(f"stopped at step {step} of {total}{of}; resume point in {resume}")


def optimizer_tensors(optimizer) -> tuple[dict[str, torch.Tensor], list]:
    """An optimizer's per-parameter state as flat tensors, and its param groups (JSON)."""
    opt = optimizer.state_dict()
    tensors = {}
    for index, state in opt["state"].items():
        for name, value in state.items():
            tensors[f"{OPTIMIZER_PREFIX}{index}.{name}"] = value if torch.is_tensor(value) else torch.tensor(value)
    return tensors, opt["param_groups"]


def restore_optimizer(optimizer, tensors: dict[str, torch.Tensor], param_groups: list) -> None:
    state: dict[int, dict] = {}
    for key, value in tensors.items():
        if key.startswith(OPTIMIZER_PREFIX):
            _, index, name = key.split(".", 2)
            state.setdefault(int(index), {})[name] = value
    optimizer.load_state_dict({"state": state, "param_groups": param_groups})


def write_resume_point(resume: Path, tensors: dict[str, torch.Tensor], meta: dict) -> None:
    """The point written beside (``resume.tmp``), then swapped in by renames: at any
    moment, a crash or a Ctrl-C included, ``resume`` or ``resume.old`` holds a whole point."""
    from safetensors.torch import save_file

    tmp, old = _beside(resume, "tmp"), _beside(resume, "old")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    save_file(tensors, str(tmp / "state.safetensors"))
    (tmp / "progress.json").write_text(json.dumps(meta))
    if (resume / "progress.json").exists():
        shutil.rmtree(old, ignore_errors=True)
        resume.rename(old)
    else:
        shutil.rmtree(resume, ignore_errors=True)
    tmp.rename(resume)
    shutil.rmtree(old, ignore_errors=True)


def remove_resume_point(resume: Path) -> None:
    """The point and what may be left beside it (a run that finished)."""
    for path in (resume, _beside(resume, "old"), _beside(resume, "tmp")):
        shutil.rmtree(path, ignore_errors=True)


def _beside(resume: Path, suffix: str) -> Path:
    return resume.with_name(f"{resume.name}.{suffix}")


def read_resume_point(resume: Path, fingerprint: str) -> tuple[dict, dict[str, torch.Tensor]] | None:
    """(meta, tensors), or None when there is no point. A point written for another
    configuration (``meta["fingerprint"]``) is refused."""
    if not (resume / "progress.json").exists() and (_beside(resume, "old") / "progress.json").exists():
        resume = _beside(resume, "old")  # stopped between the two renames of write_resume_point
    meta_file = resume / "progress.json"
    if not meta_file.exists():
        return None
    from safetensors.torch import load_file

    meta = json.loads(meta_file.read_text())
    if meta["fingerprint"] != fingerprint:
        raise ValueError(f"{resume} holds a resume point of another training configuration "
                         f"({meta['fingerprint']}, expected {fingerprint}): delete it or change --out")
    return meta, load_file(str(resume / "state.safetensors"))
