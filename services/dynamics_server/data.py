"""Transition data of the dynamics model: (I_t, a_t, I_{t+1}) triples.

``reflectvlm collect-transitions`` (``orchestrator/transitions.py``) writes a
directory with PNG frames and an index, ``transitions.jsonl``, one JSON object per
line::

    {"task": 12, "init": 0, "p": 0.5, "t": 3, "action": "insert red", "expert_action": "pick up blue",
     "executed": true, "random": true, "image": "p0.5/frames/12_0/003.png",
     "next_image": "p0.5/frames/12_0/004.png", "episode": "p0.5/12_0", "split": "train"}

Paths are relative to the directory. ``split`` is ``held_out`` for boards with task
seed >= 900 (as the VLM's split) and ``train`` otherwise; readers re-derive it from
the seed and their own threshold. Pure: files only, no MuJoCo, no torch.
"""

from __future__ import annotations

import json
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from services.sim_worker.assembly.tasksets import HELD_OUT_FROM, is_held_out  # the VLM uses the same split

INDEX_FILE = "transitions.jsonl"


@dataclass(frozen=True)
class Transition:
    task: int
    init: int
    p: float
    t: int
    action: str
    executed: bool
    image: str  # frame t, relative to root
    next_image: str  # frame t + 1
    episode: str
    expert_action: str | None = None
    random: bool = False  # the action was the random replacement of the expert's
    split: str = "train"
    root: str = ""  # the data directory (not written to the index)

    def path(self, which: str = "image") -> Path:
        return Path(self.root) / getattr(self, which)

    def to_json(self) -> dict:
        out = asdict(self)
        out.pop("root")
        return out


def split_name(task: int, held_out_from: int = HELD_OUT_FROM) -> str:
    return "held_out" if is_held_out(task, held_out_from) else "train"


def load_transitions(data_dirs: Sequence[str | Path] | str | Path) -> list[Transition]:
    """Every transition of every directory given (a directory holding the index, or
    the index file), in index order."""
    items = [data_dirs] if isinstance(data_dirs, (str, Path)) else list(data_dirs)
    out: list[Transition] = []
    for item in items:
        path = Path(item)
        file = path / INDEX_FILE if path.is_dir() else path
        if not file.exists():
            raise FileNotFoundError(f"expected a transitions index at {file} (run `reflectvlm collect-transitions` "
                                    "first)")
        root = str(file.parent)
        fields = set(Transition.__dataclass_fields__) - {"root"}
        with open(file) as f:
            for number, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    row = json.loads(line)
                    out.append(Transition(**{k: v for k, v in row.items() if k in fields}, root=root))
                except (json.JSONDecodeError, TypeError) as exc:
                    raise ValueError(f"{file}:{number}: not a transition record ({exc}); expected the fields "
                                     f"{', '.join(sorted(fields))}") from exc
    return out


def split_by_board(transitions: Iterable[Transition], held_out_from: int = HELD_OUT_FROM
                   ) -> tuple[list[Transition], list[Transition]]:
    train, held = [], []
    for tr in transitions:
        (held if is_held_out(tr.task, held_out_from) else train).append(tr)
    return train, held


def chains(transitions: Iterable[Transition], length: int) -> list[list[Transition]]:
    """Runs of ``length`` consecutive transitions of one episode (t, t+1, ...),
    one per episode start that has them, for chained imagination."""
    by_episode: dict[tuple[str, str], dict[int, Transition]] = {}
    for tr in transitions:
        by_episode.setdefault((tr.root, tr.episode), {})[tr.t] = tr
    out = []
    for (_, _), steps in sorted(by_episode.items()):
        for start in sorted(steps):
            run = [steps.get(start + k) for k in range(length)]
            if all(run):
                out.append(run)  # type: ignore[arg-type]
    return out


def read_frame(path: str | Path, size: int | None = None) -> np.ndarray:
    """An ``(H, W, 3)`` uint8 frame; resized to ``size`` x ``size`` when given
    (box filter down, bicubic up: as the model resizes its inputs)."""
    with Image.open(path) as im:
        rgb = im.convert("RGB")
        if size is not None and rgb.size != (size, size):
            method = Image.Resampling.BOX if size < rgb.size[0] else Image.Resampling.BICUBIC
            rgb = rgb.resize((size, size), method)
        return np.asarray(rgb, dtype=np.uint8)


class FrameStore:
    """Frames read once and kept (least recently used out) at one size."""

    def __init__(self, size: int | None, capacity: int = 4096):
        self.size = size
        self.capacity = capacity
        self._cache: OrderedDict[str, np.ndarray] = OrderedDict()

    def get(self, path: str | Path) -> np.ndarray:
        key = str(path)
        frame = self._cache.get(key)
        if frame is not None:
            self._cache.move_to_end(key)
            return frame
        frame = read_frame(key, self.size)
        if self.capacity:
            self._cache[key] = frame
            if len(self._cache) > self.capacity:
                self._cache.popitem(last=False)
        return frame


__all__ = [
    "HELD_OUT_FROM",
    "INDEX_FILE",
    "FrameStore",
    "Transition",
    "chains",
    "load_transitions",
    "read_frame",
    "split_by_board",
    "split_name",
]
