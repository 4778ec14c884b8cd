"""What a training run was made with, for its ``training_record.json``: the commit,
the library versions and the machine's float kernels. Training is deterministic on
one machine, but the same data and seed can train to different weights where the
CPU's kernels (torch's CPU capability) or the library versions differ, so a record
says which it had."""

from __future__ import annotations

import platform
import subprocess
from importlib import metadata
from pathlib import Path

LIBRARIES = ("torch", "transformers", "diffusers", "peft", "numpy", "mujoco")
REPO_ROOT = Path(__file__).resolve().parents[2]


def git_commit() -> str | None:
    """HEAD of the checkout this code runs from, or None outside a git checkout."""
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=REPO_ROOT).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def library_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def machine() -> dict[str, str | int | None]:
    """The CPU and accelerator the weights were computed on."""
    import torch

    return {
        "platform": platform.platform(),
        "cpu": _cpu_model(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "cuda": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    }


def provenance() -> dict:
    return {"git_commit": git_commit(), "libraries": library_versions(), "machine": machine()}


def _cpu_model() -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or None


__all__ = ["git_commit", "library_versions", "machine", "provenance"]
