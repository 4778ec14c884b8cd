"""Training curves, written as a run goes: every trainer's per-step loss and learning
rate(s) and its held-out metrics, one JSON object a line (flushed a line) in
``OUT/metrics.jsonl``, beside the checkpoint and not in ``OUT/resume`` (so they
outlive the run), and the same scalars to the reporters asked for
(:data:`REPORTERS`: ``tensorboard`` writes ``OUT/tensorboard``).

Rows: a first ``{"event": "start", "trainer": ..., "total_steps": ..., "config": ...}``
(``"event": "resume"`` when a run goes on), then ``{"step": 12, "loss": 0.53, "lr":
{"lm": 2e-4, "tower": 4e-4}, "elapsed_s": 31.2}`` per optimizer step and ``{"step":
100, "eval": {"accuracy": 0.81, ...}}`` per held-out evaluation; a trainer adds its
own keys (``phase``, ``epoch``).

A resume point records how many rows were written before it (:data:`ROWS_KEY`); the
run that continues from it keeps those and drops the rest (written after the point,
they would come again), so a stopped and resumed run has every step once. A line torn
by a crash mid-write is passed over when reading and dropped when a run goes on.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .files import write_atomic

METRICS_FILE = "metrics.jsonl"
TENSORBOARD_DIR = "tensorboard"
ROWS_KEY = "metrics_rows"  # in a resume point's JSON: the rows of OUT/metrics.jsonl written before it


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a metrics file, in order ([] when there is none); a line that is not a
    whole JSON object (the torn last line of a run killed mid-write) is passed over."""
    path = Path(path)
    if not path.is_file():
        return []
    rows = []
    for line in path.read_text(errors="replace").splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict):
            rows.append(row)
    return rows


def scalars(row: Mapping[str, Any]) -> dict[str, float]:
    """A row's numbers by tag, as every reporter and the plots name them: ``loss``,
    ``lr`` (``lr/<group>`` for several groups), ``eval/<name>`` (nested metrics as
    ``eval/by_verb/insert/accuracy``; floats only: counts and flags are not curves),
    each under the row's ``phase`` where it has one (``unet/loss``)."""
    prefix = f"{row['phase']}/" if row.get("phase") else ""
    out: dict[str, float] = {}
    if _is_number(row.get("loss")):
        out[f"{prefix}loss"] = float(row["loss"])
    lr = row.get("lr")
    if isinstance(lr, Mapping):
        out.update({f"{prefix}lr/{name}": float(value) for name, value in lr.items() if _is_number(value)})
    elif _is_number(lr):
        out[f"{prefix}lr"] = float(lr)
    if isinstance(row.get("eval"), Mapping):
        _flatten(row["eval"], f"{prefix}eval", out)
    return out


def _flatten(metrics: Mapping[str, Any], name: str, out: dict[str, float]) -> None:
    for key, value in metrics.items():
        if isinstance(value, Mapping):
            _flatten(value, f"{name}/{key}", out)
        elif isinstance(value, float):
            out[f"{name}/{key}"] = value


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


class TensorBoardReporter:
    """The rows' :func:`scalars` as TensorBoard scalars in ``OUT/tensorboard``, at their
    step. ``purge_step``: a run going on from a resume point, whose later events an
    earlier session may have written (TensorBoard hides those)."""

    def __init__(self, out: Path, purge_step: int | None) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.writer = SummaryWriter(str(out / TENSORBOARD_DIR), purge_step=purge_step)

    def write(self, row: Mapping[str, Any]) -> None:
        if "step" not in row:  # the start and resume rows
            return
        for tag, value in scalars(row).items():
            self.writer.add_scalar(tag, value, int(row["step"]))
        self.writer.flush()  # a crash loses no row that metrics.jsonl has

    def close(self) -> None:
        self.writer.close()


# what --report-to may name, beside OUT/metrics.jsonl (always written)
REPORTERS: dict[str, type[TensorBoardReporter]] = {"tensorboard": TensorBoardReporter}


def reporter_names(names: Sequence[str]) -> tuple[str, ...]:
    """``names`` checked against :data:`REPORTERS` (repeats dropped)."""
    unknown = [n for n in names if n not in REPORTERS]
    if unknown:
        raise ValueError(f"report_to expects reporters among {', '.join(REPORTERS)} (OUT/{METRICS_FILE} is "
                         f"always written), got {unknown}")
    return tuple(dict.fromkeys(names))


class TrainingLog:
    """One trainer's rows into ``OUT/metrics.jsonl`` and its reporters. Made with the
    run's output directory and ``report_to`` (names in :data:`REPORTERS`); writes
    nothing until :meth:`open`, which the trainer calls once it knows where it starts.
    ``out`` None: a run without an output directory, nothing is written."""

    def __init__(self, out: str | Path | None, trainer: str, report_to: Sequence[str] = ()) -> None:
        self.out, self.trainer = (Path(out) if out is not None else None), trainer
        self.report_to = reporter_names(report_to)
        self.path = self.out / METRICS_FILE if self.out is not None else None
        self.rows = 0  # rows in the file: a resume point records it as ROWS_KEY
        self._file = None
        self._reporters: list = []
        self._elapsed, self._opened = 0.0, time.monotonic()

    def open(self, keep: int = 0, total_steps: int | None = None, config: Mapping[str, Any] | None = None
             ) -> TrainingLog:
        """Start writing. The first ``keep`` rows of the file stay (the resume point's
        :data:`ROWS_KEY`: written before it), the rest go; ``keep`` 0 starts afresh
        (an earlier ``OUT/tensorboard`` too). Then a start or resume row."""
        self.close()
        if self.out is None:
            return self
        self.out.mkdir(parents=True, exist_ok=True)
        kept = read_metrics(self.path)[:keep] if keep > 0 else []
        write_atomic(self.path, "".join(_line(row) for row in kept).encode())
        self.rows = len(kept)
        last = max((int(row["step"]) for row in kept if _is_number(row.get("step"))), default=0)
        self._elapsed = max((float(row["elapsed_s"]) for row in kept if _is_number(row.get("elapsed_s"))),
                            default=0.0)
        self._opened = time.monotonic()
        if not kept:
            shutil.rmtree(self.out / TENSORBOARD_DIR, ignore_errors=True)
        self._file = open(self.path, "a")  # closed by close()
        self._reporters = [REPORTERS[name](self.out, last + 1 if kept else None) for name in self.report_to]
        head: dict[str, Any] = {"event": "resume" if kept else "start", "trainer": self.trainer,
                                "total_steps": total_steps,
                                "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        self._write({**head, "from_step": last} if kept else {**head, "config": dict(config or {})})
        return self

    def step(self, step: int, loss: float, lr: float | Mapping[str, float], **fields: Any) -> None:
        """One optimizer step: ``step`` counts the steps done (1 after the first)."""
        lr = {name: float(value) for name, value in lr.items()} if isinstance(lr, Mapping) else float(lr)
        self._write({"step": int(step), **fields, "loss": float(loss), "lr": lr})

    def eval(self, step: int, metrics: Mapping[str, Any], **fields: Any) -> None:
        """Held-out metrics after ``step`` steps."""
        self._write({"step": int(step), **fields, "eval": dict(metrics)})

    def _write(self, row: dict[str, Any]) -> None:
        if self.out is None:
            return
        if self._file is None:
            raise RuntimeError(f"{self.path}: TrainingLog.open() before writing rows")
        row["elapsed_s"] = round(self._elapsed + time.monotonic() - self._opened, 3)
        self._file.write(_line(row))
        self._file.flush()
        self.rows += 1
        for reporter in self._reporters:
            reporter.write(row)

    def close(self) -> None:
        """Flush and close the file and the reporters (again: nothing)."""
        if self._file is not None:
            self._file.close()
            self._file = None
        for reporter in self._reporters:
            reporter.close()
        self._reporters = []

    def __enter__(self) -> TrainingLog:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _line(row: Mapping[str, Any]) -> str:
    return json.dumps(row, default=_plain) + "\n"


def _plain(value: Any) -> Any:
    """numpy and torch scalars as Python numbers; anything else as its text."""
    return value.item() if hasattr(value, "item") else str(value)


__all__ = ["METRICS_FILE", "REPORTERS", "ROWS_KEY", "TENSORBOARD_DIR", "TensorBoardReporter", "TrainingLog",
           "read_metrics", "reporter_names", "scalars"]
