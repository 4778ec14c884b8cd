"""Training curves drawn from the rows trainers write (``metrics.jsonl``,
:mod:`services.common.training_log`): the loss (raw and smoothed), the learning
rate(s) and the held-out metrics, of one training output directory or of every
iteration of a DAgger run (one curve each, labelled), as a PNG. ``reflectvlm
plot-training`` and the episode viewer call :func:`plot_training`."""

from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np

from services.common.training_log import METRICS_FILE, read_metrics, scalars

MAX_EVAL_PANELS = 6  # held-out measures drawn (a panel each, its breakdowns as lines), the first written first
SEARCHED = (METRICS_FILE, f"*/{METRICS_FILE}", f"*/*/{METRICS_FILE}")  # under the run directory, in this order
_ITERATION = re.compile(r"iter_(\d+)")


def find_metrics(run_dir: str | Path) -> list[tuple[str, Path]]:
    """(label, metrics file) of every curve under ``run_dir``: its own ``metrics.jsonl``
    (labelled with its name), else those one or two directories down (a DAgger run's
    ``iter_K/checkpoint``, labelled ``iter K``), in natural order; [] when there is none."""
    run = Path(run_dir)
    if (run / METRICS_FILE).is_file():
        return [(run.resolve().name, run / METRICS_FILE)]
    found = {p for pattern in SEARCHED[1:] for p in run.glob(pattern) if p.is_file()}
    return [(_label(p.parent.relative_to(run)), p) for p in sorted(found, key=lambda p: _natural(p.relative_to(run)))]


def _label(where: Path) -> str:
    parts = where.parts
    iteration = _ITERATION.fullmatch(parts[0])
    if iteration and parts[1:] in ((), ("checkpoint",)):
        return f"iter {int(iteration[1])}"
    return where.as_posix()


def _natural(path: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.as_posix())]


def curves(rows: list[dict]) -> dict[str, tuple[list[int], list[float]]]:
    """Each tag of the rows' :func:`~services.common.training_log.scalars` as (steps, values)."""
    out: dict[str, tuple[list[int], list[float]]] = {}
    for row in rows:
        if "step" not in row:
            continue
        for tag, value in scalars(row).items():
            steps, values = out.setdefault(tag, ([], []))
            steps.append(int(row["step"]))
            values.append(value)
    return out


def smoothed(values: list[float], window: int) -> np.ndarray:
    """The trailing mean over ``window`` values (fewer at the start)."""
    x = np.asarray(values, dtype=float)
    total = np.concatenate([[0.0], np.cumsum(x)])
    end = np.arange(1, len(x) + 1)
    start = np.maximum(0, end - window)
    return (total[end] - total[start]) / (end - start)


def _kind(tag: str) -> str:
    parts = tag.split("/")
    if "eval" in parts:
        return "eval"
    return "loss" if parts[-1] == "loss" else "lr"


def _eval_name(tag: str) -> str:
    """A held-out metric's name without the phase: ``unet/eval/held_out_loss`` -> ``held_out_loss``."""
    parts = tag.split("/")
    return "/".join(parts[parts.index("eval") + 1:])


def _eval_panel(tag: str) -> tuple[str, str]:
    """(panel, line) of a held-out metric: one panel per measure, a line per breakdown
    and phase, e.g. ``eval/by_verb/insert/accuracy`` -> (``accuracy``, ``by_verb/insert``),
    ``eval/accuracy`` -> (``accuracy``, ``all``), ``unet/eval/held_out_loss`` ->
    (``held_out_loss``, ``unet``)."""
    phase = tag.split("/eval/")[0] if "/eval/" in tag else ""
    *breakdown, measure = _eval_name(tag).split("/")
    return measure, " ".join(x for x in (phase, "/".join(breakdown)) if x) or "all"


def plot_training(run_dir: str | Path) -> bytes:
    """The PNG of the curves of :func:`find_metrics` (``run_dir``): loss, learning rate
    and up to :data:`MAX_EVAL_PANELS` held-out metrics, one line per run and tag.
    Raises FileNotFoundError when there is no metrics file there, saying where it looked."""
    from matplotlib.figure import Figure

    run = Path(run_dir)
    if not run.is_dir():
        raise NotADirectoryError(f"expected a training output or DAgger run directory, got {run} (not a directory)")
    runs = [(label, curves(read_metrics(path))) for label, path in find_metrics(run)]
    if not runs:
        looked = ", ".join(f"{run}/{pattern}" for pattern in SEARCHED)
        raise FileNotFoundError(f"no training curves in {run}: looked for {looked} (trainers write "
                                f"OUT/{METRICS_FILE}; a DAgger run's are in iter_K/checkpoint)")
    evals: dict[str, None] = {}
    for _, tags in runs:
        for tag in tags:
            if _kind(tag) == "eval":
                evals.setdefault(_eval_panel(tag)[0])
    shown = list(evals)[:MAX_EVAL_PANELS]  # in the order first written
    panels = ["loss", "learning rate", *shown]
    columns = 2
    rows = -(-len(panels) // columns)
    figure = Figure(figsize=(6.5 * columns, 3.4 * rows), dpi=100, layout="constrained")
    axes = {name: figure.add_subplot(rows, columns, k + 1) for k, name in enumerate(panels)}
    several = len(runs) > 1
    for k, (label, tags) in enumerate(runs):
        color = f"C{k % 10}" if several else None  # one colour a run; one a tag when there is one run
        styles = iter(["-", "--", ":", "-."] * len(tags))  # a run's learning rates told apart
        for tag, (steps, values) in tags.items():
            kind = _kind(tag)
            name = f"{label} {tag}" if several else tag
            if kind == "loss":
                window = max(1, min(50, len(values) // 10))
                (raw,) = axes["loss"].plot(steps, values, color=color, alpha=0.25, linewidth=0.8)
                axes["loss"].plot(steps, smoothed(values, window), color=raw.get_color(), linewidth=1.6,
                                  label=f"{name} (mean of {window})")
            elif kind == "lr":
                axes["learning rate"].plot(steps, values, color=color, linestyle=next(styles), linewidth=1.2,
                                           label=name)
            elif _eval_panel(tag)[0] in axes:
                panel, line = _eval_panel(tag)
                shown_as = f"{label} {line}" if several else line
                (drawn,) = axes[panel].plot(steps, values, "o-", color=color if several and line == "all" else None,
                                            markersize=4, linewidth=1.2, label=shown_as)
                axes[panel].annotate(f"{values[-1]:.3g}", (steps[-1], values[-1]), xytext=(4, 0),
                                     textcoords="offset points", fontsize=7, color=drawn.get_color(), va="center")
    for name, ax in axes.items():
        if name != "loss" and axes["loss"].lines:  # held-out points on the loss's steps, however few they are
            ax.set_xlim(axes["loss"].get_xlim())
        ax.set_title(name if name in ("loss", "learning rate") else f"held out: {name}", fontsize=10)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=8)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[1]:
            ax.legend(fontsize=7)
    figure.suptitle(f"training curves: {run.resolve().name}", fontsize=11)
    buffer = io.BytesIO()
    figure.savefig(buffer, format="png")
    return buffer.getvalue()


__all__ = ["MAX_EVAL_PANELS", "curves", "find_metrics", "plot_training", "smoothed"]
