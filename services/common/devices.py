"""Where a model runs: one reading of the ``device`` setting for both model servers,
and the lock every checkpoint load holds."""

from __future__ import annotations

import threading
from typing import Literal

import torch

DeviceName = Literal["auto", "cpu", "cuda"]

# transformers and diffusers build a model on the meta device by patching torch
# process-wide while they load; a second load in another thread then gets meta
# tensors ("Cannot copy out of meta tensor"). Every from_pretrained holds this.
MODEL_LOADING = threading.Lock()


class DeviceError(ValueError):
    """A device that this machine does not have."""


def pick_device(device: str | None) -> torch.device:
    """``auto`` (or ``None``): CUDA when torch sees a GPU, else the CPU; ``cuda`` on a
    machine without one is refused with the reason, rather than failing at the first
    forward pass."""
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    chosen = torch.device(device)
    if chosen.type == "cuda" and not torch.cuda.is_available():
        raise DeviceError(f"device {device!r} was asked for, but torch sees no CUDA GPU here "
                          f"(torch {torch.__version__}, CUDA build: {torch.version.cuda or 'no'}); "
                          "use 'cpu' or 'auto'")
    return chosen
