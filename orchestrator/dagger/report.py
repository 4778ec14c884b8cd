"""What a DAgger run reports: each iteration's ``summary.json`` (what it rolled out,
trained and scored, and its rows of the paper's Table 1), the run's ``summary.json``
and ``table.md``, and :func:`variant_table`, the table of one or more runs
(``reflectvlm dagger-table``)."""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

from ..data.files import write_json
from ..evaluate import load_results, markdown_header, markdown_row
from .state import PHASES, DaggerState

SUMMARY_FILE = "summary.json"
TABLE_FILE = "table.md"

# paper Table 1: (name, trained with reflect data, test mode)
VARIANTS = (
    ("w/o reflect", False, "propose"),
    ("w/o reflect@test", True, "propose"),
    ("reflect w/ diffusion", True, "reflect-diffusion"),
    ("reflect w/ sim", True, "reflect-sim"),
)

# the paper's success % of each variant by iteration (Table 1; iteration 0 is its
# behaviour-cloned model, evaluated with propose only): the row ``dagger-table`` puts
# beside each of ours
PAPER_SUCCESS = {
    "w/o reflect": {0: 47.8, 1: 58.2, 2: 74.4, 3: 77.8},
    "w/o reflect@test": {0: 47.8, 1: 64.4, 2: 76.0, 3: 82.2},
    "reflect w/ diffusion": {1: 66.2, 2: 75.8, 3: 82.4},
    "reflect w/ sim": {1: 66.8, 2: 75.4, 3: 85.4},
}
PAPER_LABEL = "paper: "


# ---------------------------------------------------------------------- the summaries


def iteration_summary(state: DaggerState, k: int) -> dict:
    """Iteration k's record: what it rolled out, trained and scored, and its Table 1
    rows. Iteration 0 (an evaluation of ``--init`` added by ``dagger-eval``) has only
    the evaluation."""
    config = state.data["config"]
    reflect_data = bool(config["reflect_data"])
    phases = state.phases(k)
    evaluation = phases.get("evaluate", {})
    variants = {}
    for mode, m in evaluation.get("modes", {}).items():
        variants[variant_name(reflect_data, mode)] = {
            "mode": mode, "trained_with_reflect_data": reflect_data,
            "success_rate": m["success_rate"], "success_std": m["success_std"],
            "seeds": len(m["success_by_seed"]), "episodes": m["completed"]}
    summary = {"run": state.data["run"], "iteration": k, "trained_with_reflect_data": reflect_data}
    if k == 0:
        init = Path(config["init"])
        from services.vlm_server.model import checkpoint_version

        return {**summary, "policy": str(init), "policy_version": checkpoint_version(init) if init.is_dir() else None,
                "evaluation": evaluation, "variants": variants}
    restored = state.data["iterations"].get(str(k), {}).get("restored")
    if restored is not None:  # made again from an export (reflectvlm dagger-restore)
        summary["restored"] = {**restored, "differences": restored_differences(state, k)}
    if "enqueue" not in phases:  # restored, its rollouts not made again yet: what the export recorded
        return {**summary, "policy_version": restored["recorded"]["policy_version"], "training": phases["train"],
                "reload": phases["reload"], "evaluation": evaluation, "variants": variants}
    enqueue, rollouts, aggregate_ = phases["enqueue"], phases["rollouts"], phases["aggregate"]
    return {
        **summary,
        "policy": enqueue["policy"],
        "policy_version": enqueue["policy_version"],
        "rollouts": {"jobs": len(enqueue["jobs"]), "complete": rollouts["complete"],
                     "failed": len(rollouts["failed"]), "wall_s": rollouts["wall_s"],
                     "rollouts_per_min": rollouts["rollouts_per_min"], "workers": rollouts.get("workers"),
                     "p": config["p"],
                     "horizon": config["horizon"]},
        "dataset": aggregate_["dataset"],
        "train_data": aggregate_["train_data"],
        "training": phases["train"],
        "reload": phases["reload"],
        "evaluation": evaluation,
        "variants": variants,
    }


RESTORE_COMPARED = {"rollouts": ("complete",), "dataset": ("episodes", "episodes_successful", "steps", "learner_steps")}


def restored_differences(state: DaggerState, k: int) -> list[str]:
    """Where iteration k's rollouts made again differ from what its export recorded
    (empty when they agree, when they are not made again yet, or when the iteration
    was not restored)."""
    iteration = state.data["iterations"].get(str(k), {})
    recorded = iteration.get("restored", {}).get("recorded")
    phases = iteration.get("phases", {})
    if not recorded or "aggregate" not in phases:
        return []
    now = {"rollouts": phases["rollouts"], "dataset": phases["aggregate"]["dataset"]}
    out = [f"{part}.{field}: recorded {recorded[part][field]}, now {now[part].get(field)}"
           for part, fields in RESTORE_COMPARED.items() for field in fields
           if recorded[part][field] != now[part].get(field)]
    if recorded["policy_version"] != phases["enqueue"]["policy_version"]:
        out.append(f"policy_version: recorded {recorded['policy_version']}, now {phases['enqueue']['policy_version']}")
    return out


def write_iteration_summary(state: DaggerState, k: int) -> dict:
    summary = iteration_summary(state, k)
    write_json(state.path.parent / f"iter_{k}" / SUMMARY_FILE, summary)
    return summary


def write_run_summary(state: DaggerState) -> dict:
    """``summary.json`` and ``table.md`` of the run: every finished iteration, and
    iteration 0 when it was evaluated."""
    config = state.data["config"]
    finished = [k for k in range(1, config["iterations"] + 1) if state.done(k, PHASES[-1])]
    if state.done(0, "evaluate"):
        finished.insert(0, 0)
    iterations = [iteration_summary(state, k) for k in finished]
    table = variant_table(iterations)
    summary = {"run": state.data["run"], "config": config, "command": state.data.get("command"),
               "iterations": iterations, "table": table}
    write_json(state.path.parent / SUMMARY_FILE, summary)
    (state.path.parent / TABLE_FILE).write_text(table + "\n")
    return summary


# -------------------------------------------------------------------------- the table


def variant_name(reflect_data: bool, mode: str) -> str:
    """The paper's Table 1 name of (trained with reflect data?, test mode)."""
    for name, with_reflect, test_mode in VARIANTS:
        if (with_reflect, test_mode) == (reflect_data, mode):
            return name
    return f"{'trained w/' if reflect_data else 'trained w/o'} reflect data, tested {mode}"


def load_run(run_dir: Path) -> list[dict]:
    """The iteration summaries of a run directory (``iter_*/summary.json``)."""
    run_dir = Path(run_dir)
    files = sorted(run_dir.glob("iter_*/summary.json"), key=lambda p: int(p.parent.name.split("_")[1]))
    if not files:
        raise FileNotFoundError(f"{run_dir} holds no iteration summary (iter_*/summary.json): not a DAgger run, "
                                "or its first iteration has not finished")
    summaries = [json.loads(f.read_text()) for f in files]
    for f, summary in zip(files, summaries, strict=True):
        evaluation = summary.get("evaluation", {})
        beside = f.parent / "eval"  # an export or a moved run: its episodes lie beside the summary
        if evaluation.get("eval_dir") and not Path(evaluation["eval_dir"]).is_dir() and beside.is_dir():
            evaluation["eval_dir"] = str(beside)
    return summaries


def refused_percent(episodes: Iterable[dict]) -> float | None:
    """% of steps whose action the simulator refused (picking up with a full gripper,
    inserting with an empty one, lifting a piece another rests on): the states a
    policy trained on expert states alone never saw, which DAgger labels. None
    when there was no step."""
    steps = [s for episode in episodes for s in episode.get("steps", [])]
    return 100.0 * sum(not s.get("executed", True) for s in steps) / len(steps) if steps else None


def _success_cell(summary: dict, variant: dict) -> str:
    cell = f"{variant['success_rate']:.1f}"
    if variant.get("seeds", 1) > 1:
        cell += f" ± {variant['success_std']:.1f}"
    return cell


def _refused_cell(summary: dict, variant: dict) -> str:
    eval_dir = summary.get("evaluation", {}).get("eval_dir")
    rows = load_results(Path(eval_dir)).values() if eval_dir else ()
    value = refused_percent(r for r in rows if r["mode"] == variant["mode"])
    return "-" if value is None else f"{value:.1f}"


# what a Table 1 cell shows (dagger-table --metric NAME)
TABLE_METRICS: dict[str, Callable[[dict, dict], str]] = {"success": _success_cell, "refused": _refused_cell}


def variant_table(iterations: Sequence[dict], metric: str = "success", paper: bool = False) -> str:
    """Markdown: one row per variant (paper Table 1 order first), one column per
    iteration; a cell is the variant's ``metric`` (``TABLE_METRICS``): success % (±
    std over seeds when there are several), or ``refused_percent``; a cell whose episode
    count differs from the table's most common one shows it (``n=20``). ``iterations``
    may come from several runs (e.g. one with and one without ``--no-reflect-data``);
    a variant two runs both have is shown once per run. ``paper``: under each of the
    paper's variants, its row of Table 1 in the same columns (success only)."""
    if metric not in TABLE_METRICS:
        raise ValueError(f"unknown table metric {metric!r}; expected one of {', '.join(TABLE_METRICS)}")
    if paper and metric != "success":
        raise ValueError(f"the paper's rows are success %; the table's metric is {metric!r}")
    cell_of = TABLE_METRICS[metric]
    rows: dict[str, dict[int, str]] = {}
    owners: dict[str, set[str]] = {}
    for summary in iterations:
        for name in summary.get("variants", {}):
            owners.setdefault(name, set()).add(summary.get("run", "?"))
    columns = sorted({int(s["iteration"]) for s in iterations})
    counts = [v.get("episodes") for s in iterations for v in s.get("variants", {}).values() if v.get("episodes")]
    usual = max(set(counts), key=lambda n: (counts.count(n), n)) if counts else None  # a tie: the larger
    for summary in iterations:
        for name, v in summary.get("variants", {}).items():
            label = name if len(owners[name]) == 1 else f"{name} ({summary.get('run', '?')})"
            cell = cell_of(summary, v)
            if v.get("episodes") and v["episodes"] != usual:  # a cell measured on fewer (or more) episodes says so
                cell += f" (n={v['episodes']})"
            rows.setdefault(label, {})[int(summary["iteration"])] = cell
    order = [name for name, _, _ in VARIANTS]

    def rank(label: str) -> tuple[int, str]:
        base = label.split(" (")[0]
        return (order.index(base) if base in order else len(order), label)

    header = ["variant"] + [f"iter {k}" for k in columns]
    lines = markdown_header(header)
    with_paper_row: set[str] = set()
    for label in sorted(rows, key=rank):
        lines.append(markdown_row([label] + [rows[label].get(k, "-") for k in columns]))
        base = label.split(" (")[0]
        theirs = PAPER_SUCCESS.get(base) if paper else None  # once per variant, under its first run's row
        if theirs and base not in with_paper_row:
            with_paper_row.add(base)
            paper_cells = [f"{theirs[k]:.1f}" if k in theirs else "-" for k in columns]
            lines.append(markdown_row([PAPER_LABEL + base] + paper_cells))
    if not rows:
        lines.append("| (no evaluated iteration yet) |" + " - |" * len(columns))
    return "\n".join(lines)


# ------------------------------------------------------------------ the phases' times


def _minutes(seconds: float | None) -> str:
    return "-" if seconds is None else f"{seconds / 60:.1f}"


def _evaluation_cell(summary: dict) -> str:
    """Per mode: episodes and mean seconds an episode (from the episode records),
    then the evaluation runs' recorded wall time where every run recorded one."""
    evaluation = summary.get("evaluation", {})
    eval_dir = evaluation.get("eval_dir")
    rows = list(load_results(Path(eval_dir)).values()) if eval_dir else []
    parts = []
    for mode in sorted(evaluation.get("modes", {})):
        walls = [r["wall_s"] for r in rows if r["mode"] == mode and r.get("wall_s") is not None]
        n = evaluation["modes"][mode].get("episodes", len(walls))
        parts.append(f"{mode} {n} eps" + (f", {sum(walls) / len(walls):.1f} s/ep" if walls else ""))
    added = evaluation.get("added", [])
    if added and all("wall_s" in a for a in added):
        parts.append(f"{_minutes(sum(a['wall_s'] for a in added))} min in all")
    return "; ".join(parts) or "-"


def phase_table(iterations: Sequence[dict]) -> str:
    """Markdown: one row per (run, iteration) with the wall time of its phases, so a
    user can plan a run: rollouts (minutes, rollouts a minute and the workers that
    made them, the states the expert relabelled), training (examples, optimizer steps,
    minutes, seconds a step) and evaluation (per mode, episodes and seconds an
    episode). An iteration restored from an export whose rollouts are not made again
    yet shows the rollout time the export recorded."""
    header = ["run", "iter", "rollouts min", "rollouts/min (workers)", "states", "train examples", "train steps",
              "train min", "s/step", "evaluation"]
    lines = markdown_header(header)
    for s in sorted(iterations, key=lambda s: (s.get("run", "?"), int(s["iteration"]))):
        rollouts, training = s.get("rollouts"), s.get("training") or {}
        if rollouts:
            workers = f" ({rollouts['workers']})" if rollouts.get("workers") else ""
            rollout_cells = [_minutes(rollouts["wall_s"]), f"{rollouts['rollouts_per_min']:.1f}{workers}",
                             str(s.get("dataset", {}).get("steps", "-"))]
        elif s.get("restored"):
            rollout_cells = [_minutes(s["restored"]["recorded"].get("rollouts_wall_s")) + " (recorded)", "-", "-"]
        else:  # iteration 0: the --init policy, nothing rolled out or trained
            rollout_cells = ["-", "-", "-"]
        steps, seconds = training.get("steps"), training.get("train_seconds")
        train_cells = [str(training.get("train_examples", "-")), str(steps or "-"), _minutes(seconds),
                       f"{seconds / steps:.2f}" if steps and seconds else "-"]
        lines.append(markdown_row([s.get("run", "?"), str(s["iteration"])] + rollout_cells + train_cells
                          + [_evaluation_cell(s)]))
    return "\n".join(lines)


__all__ = ["PAPER_SUCCESS", "SUMMARY_FILE", "TABLE_FILE", "TABLE_METRICS", "VARIANTS", "iteration_summary", "load_run",
           "phase_table", "refused_percent", "variant_name", "variant_table", "write_iteration_summary",
           "write_run_summary"]
