"""Collected data as a LeRobot dataset (``reflectvlm export-lerobot DATA --out DIR``):
expert or noisy-expert episodes (``reflectvlm collect``) or DAgger rollouts, written in
LeRobot's format, codebase version v3.0 (lerobot 0.4 and later), with pyarrow alone
(neither lerobot nor ``datasets`` is needed to write it)::

    OUT/meta/info.json                            codebase_version, fps, features, totals, path templates
    OUT/meta/stats.json                           per feature: min, max, mean, std, count, q01 .. q99
    OUT/meta/tasks.parquet                        task (the index) -> task_index
    OUT/meta/episodes/chunk-000/file-000.parquet  one row per episode: length, frame range, data file,
                                                  stats/<feature>/<stat>, and where it came from
    OUT/data/chunk-CCC/file-FFF.parquet           one row per frame, one row group per episode
    OUT/README.md                                 the hub's dataset card (tag LeRobot)

The mapping (docs/vlm.md, "The LeRobot export"): one LeRobot episode per
collected episode; frame t (t = 0 .. T-1 of its T steps) holds the observation the
policy saw before step t and the step's action. Images are ``image`` features: the
collected PNG bytes embedded in the parquet as they are (no re-encode, no video).
The task is the instruction with the board's colours (:func:`task_text`); the full
propose prompt of the state is a per-frame string. Actions are the action text and
its (verb, colour) indices in the one grammar of :mod:`services.common.actions`.

The same input gives the same bytes. Statistics are LeRobot's: per episode (images
per channel in [0, 1], exact quantiles), then aggregated over episodes the way
lerobot aggregates them.
"""

from __future__ import annotations

import json
import os
import re
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from tqdm import tqdm

from services.common.actions import COLORS, DONE, VERBS, Action, ActionError, format_action, parse_action
from services.common.images import ImageError, png_bytes_to_image, png_size
from services.vlm_server.prompts import format_colors, propose_prompt

from .episodes import EPISODES_DIR, FRAMES_DIR, GOAL_FRAME, frame_name
from .files import write_json
from .relabel import load_episodes

CODEBASE_VERSION = "v3.0"
FPS = 1  # one frame per decision, not a control rate: timestamp = frame_index
ROBOT_TYPE = "reflectvlm-gripper"  # the simulator's floating parallel-jaw gripper
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = f"data/{CHUNK_FILE}.parquet"
EPISODES_PATH = f"meta/episodes/{CHUNK_FILE}.parquet"
INFO_FILE, STATS_FILE, TASKS_FILE, CARD_FILE = "meta/info.json", "meta/stats.json", "meta/tasks.parquet", "README.md"
VIDEO_FILES_MB = 200  # LeRobot's default; kept in info.json though no video is written (video_path is null)

IMAGE, GOAL_IMAGE = "observation.image", "observation.goal_image"
ACTION_VERBS: tuple[str, ...] = (*VERBS, DONE)  # action[0] indexes this
NO_COLOR = -1  # action[1] of done; otherwise an index into COLORS (the palette, not the board's list)
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
QUANTILE_KEYS = tuple(f"q{round(q * 100):02d}" for q in QUANTILES)
TASK_TEMPLATE = "Assemble the puzzle with the robot arm so that it matches the goal image. The pieces are: {colors}."

ROLLOUTS_DIR = "rollouts"  # a DAgger iteration's job directories (orchestrator.dagger.loop)
_ITERATION = re.compile(r"iter_(\d+)")
EXPECTED = ("expected collected data: a `reflectvlm collect` output or one DAgger job's directory "
            f"({EPISODES_DIR}/<task>_<init>.json beside {FRAMES_DIR}/<task>_<init>/), or a DAgger run, iteration "
            f"or rollouts directory (iter_<k>/{ROLLOUTS_DIR}/t<task>_s<init>/{EPISODES_DIR}/)")


class NotCollectedData(ValueError):
    """DATA is not a directory of collected episodes; the message says what was expected and what came."""


# ------------------------------------------------------------------------- the mapping


def encode_action(text: str) -> list[int]:
    """``[verb, color]``: the verb's index in :data:`ACTION_VERBS`, the colour's in
    :data:`COLORS` (:data:`NO_COLOR` for done). Raises ActionError for text outside the grammar."""
    action = parse_action(text)
    return [ACTION_VERBS.index(action.verb), NO_COLOR if action.color is None else COLORS.index(action.color)]


def decode_action(vector) -> str:
    """The action text of :func:`encode_action`'s ``[verb, color]``."""
    verb, color = (int(x) for x in vector)
    return format_action(Action(ACTION_VERBS[verb], None if color == NO_COLOR else COLORS[color]))


def task_text(colors) -> str:
    """An episode's LeRobot task: the instruction of the paper's prompts (appendix
    "Prompts"), with the board's colours; the goal itself is ``observation.goal_image``."""
    return TASK_TEMPLATE.format(colors=format_colors(colors))


def lerobot_features(height: int, width: int) -> dict[str, dict]:
    """``info.json``'s features: ours, then LeRobot's five it fills in for every frame."""
    def image() -> dict:
        return {"dtype": "image", "shape": [height, width, 3], "names": ["height", "width", "channels"]}

    def action() -> dict:
        return {"dtype": "int64", "shape": [2], "names": ["verb", "color"],
                "info": {"verb": list(ACTION_VERBS), "color": list(COLORS), "no_color": NO_COLOR}}

    def scalar(dtype: str) -> dict:
        return {"dtype": dtype, "shape": [1], "names": None}

    return {
        IMAGE: image(),  # frame t: what the policy saw before step t
        GOAL_IMAGE: image(),  # the episode's goal frame, on every frame
        "action": action(),  # executed at step t
        "expert_action": action(),  # the label a*_t (the same as action in expert data)
        "text.action": scalar("string"),
        "text.expert_action": scalar("string"),
        "text.prompt": scalar("string"),  # the propose prompt of the state (history: the executed actions)
        "executed": scalar("bool"),  # False: a precondition failed, the step was spent and nothing moved
        "next.done": scalar("bool"),  # the episode's last frame
        "next.success": scalar("bool"),  # the last frame of an episode that succeeded
        "timestamp": scalar("float32"),
        "frame_index": scalar("int64"),
        "episode_index": scalar("int64"),
        "index": scalar("int64"),
        "task_index": scalar("int64"),
    }


_ARROW_TYPES = {"int64": pa.int64(), "float32": pa.float32(), "bool": pa.bool_(), "string": pa.string()}
_IMAGE_TYPE = pa.struct([("bytes", pa.binary()), ("path", pa.string())])  # datasets.Image's storage


def _arrow_type(feature: dict) -> pa.DataType:
    if feature["dtype"] == "image":
        return _IMAGE_TYPE
    value = _ARROW_TYPES[feature["dtype"]]
    return value if feature["shape"] == [1] else pa.list_(value, feature["shape"][0])


def _hf_feature(feature: dict) -> dict:
    """The feature as ``datasets`` serializes it ("Sequence" is read by datasets 2 to 5)."""
    if feature["dtype"] == "image":
        return {"_type": "Image"}
    value = {"dtype": feature["dtype"], "_type": "Value"}
    return value if feature["shape"] == [1] else {"feature": value, "length": feature["shape"][0], "_type": "Sequence"}


def data_schema(features: dict[str, dict]) -> pa.Schema:
    """The frames' arrow schema, with the ``huggingface`` metadata that makes ``datasets``
    (and so lerobot) read image columns as images."""
    hf = {"info": {"features": {key: _hf_feature(ft) for key, ft in features.items()}}}
    return pa.schema([pa.field(key, _arrow_type(ft)) for key, ft in features.items()],
                     metadata={"huggingface": json.dumps(hf)})


# ------------------------------------------------------------------------------ input


@dataclass(frozen=True)
class SourceEpisode:
    """One collected episode: its record, and the directory in collect's layout it lies in."""

    root: Path  # DATA itself, or a DAgger job's directory
    path: Path  # its JSON
    record: dict

    @property
    def frames_dir(self) -> Path:
        record = self.record
        return self.root / (record.get("frames_dir") or f"{FRAMES_DIR}/{record['task']['seed']}_{record['init_seed']}")


def _job_dirs(rollouts: Path) -> list[Path]:
    """A DAgger iteration's published job directories (staging ones start with a dot)."""
    return sorted(p for p in rollouts.iterdir() if not p.name.startswith(".") and (p / EPISODES_DIR).is_dir())


def _what_is_there(path: Path) -> str:
    names = sorted(p.name + ("/" if p.is_dir() else "") for p in path.iterdir())
    return ", ".join(names[:8]) + (f" and {len(names) - 8} more" if len(names) > 8 else "") if names else "nothing"


def find_episodes(data_dir: Path) -> tuple[str, list[SourceEpisode]]:
    """``(kind, episodes)`` of DATA (see :data:`EXPECTED`), in a fixed order: DAgger
    iterations in order, then by (task seed, init seed) and file."""
    data_dir = Path(data_dir)
    if not data_dir.is_dir():
        raise NotCollectedData(f"{data_dir} is not a directory; {EXPECTED}")
    if (data_dir / EPISODES_DIR).is_dir():
        kind, roots = "collection", [(0, data_dir)]
    else:
        iterations = sorted((int(m.group(1)), p) for p in data_dir.iterdir()
                            if (m := _ITERATION.fullmatch(p.name)) and (p / ROLLOUTS_DIR).is_dir())
        if iterations:
            kind, roots = "DAgger run", [(k, job) for k, it in iterations for job in _job_dirs(it / ROLLOUTS_DIR)]
        elif (data_dir / ROLLOUTS_DIR).is_dir():
            kind, roots = "DAgger iteration", [(0, job) for job in _job_dirs(data_dir / ROLLOUTS_DIR)]
        else:
            kind, roots = "DAgger rollouts", [(0, job) for job in _job_dirs(data_dir)]
    found = [(order, SourceEpisode(root, stored.path, stored.record))
             for order, root in roots for stored in load_episodes(root)]
    if not found:
        bare = any(_ITERATION.fullmatch(p.name) and p.is_dir() for p in data_dir.iterdir())
        hint = (" (DAgger iterations without rollouts: a `dagger-export` copy keeps none; export the run directory "
                "itself)") if bare and kind == "DAgger rollouts" else ""
        raise NotCollectedData(f"{data_dir}: no episode records; {EXPECTED}; found: {_what_is_there(data_dir)}{hint}")
    found.sort(key=lambda item: (item[0], int(item[1].record["task"]["seed"]), int(item[1].record["init_seed"]),
                                 str(item[1].path)))
    return kind, [episode for _, episode in found]


def _read_frame(path: Path, episode: SourceEpisode, size: tuple[int, int] | None) -> bytes:
    """A frame's PNG bytes, checked: 8-bit RGB, and ``size`` (width, height) when given."""
    if not path.is_file():
        steps = len(episode.record["steps"])
        raise FileNotFoundError(f"{episode.path}: frame {path} is missing; expected {GOAL_FRAME} and "
                                f"{frame_name(0)}..{frame_name(steps - 1)} (or more) in {episode.frames_dir}")
    png = path.read_bytes()
    try:
        got = png_size(png)
    except ImageError as exc:
        raise ImageError(f"{path}: {exc}") from exc
    if png[24:26] != b"\x08\x02":  # IHDR: bit depth 8, colour type 2 (RGB)
        raise ImageError(f"{path}: expected an 8-bit RGB PNG (the simulator's frames), got bit depth {png[24]} "
                         f"colour type {png[25]}")
    if size is not None and got != size:
        raise ImageError(f"{path} is {got[0]}x{got[1]}, the dataset's frames are {size[0]}x{size[1]} (from the first "
                         "episode): export data of one --image-size")
    return png


# ----------------------------------------------------------------------------- stats


def _vector_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """LeRobot's statistics of ``values`` (N, k) per column; quantiles exact."""
    stats = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
             "count": np.array([len(values)])}
    stats.update(zip(QUANTILE_KEYS, np.quantile(values, QUANTILES, axis=0), strict=True))
    return stats


def _downsample(image: np.ndarray) -> np.ndarray:
    """LeRobot's: a frame of 300 px or more is strided down to about 150 px for its statistics."""
    height, width = image.shape[:2]
    if max(height, width) < 300:
        return image
    step = int(max(height, width) / 150)
    return image[::step, ::step]


def _image_stats(histograms: np.ndarray, frames: int) -> dict[str, np.ndarray]:
    """Per-channel statistics in [0, 1], shaped (3, 1, 1), from pixel counts (3, 256)
    of ``frames`` frames; quantiles as ``np.quantile`` would give them on the pixels."""
    values = np.arange(256) / 255.0
    total = histograms[0].sum()
    mean = histograms @ values / total
    std = np.sqrt(np.maximum(histograms @ values**2 / total - mean**2, 0.0))
    present = histograms > 0
    cumulative = np.cumsum(histograms, axis=1)

    def order_statistic(channel: int, k: int) -> float:  # the k-th smallest pixel value (0-based)
        return values[int(np.searchsorted(cumulative[channel], k, side="right"))]

    quantiles = []
    for q in QUANTILES:
        position = q * (total - 1)
        low, frac = int(np.floor(position)), position - np.floor(position)
        quantiles.append([order_statistic(c, low) + frac * (order_statistic(c, min(low + 1, total - 1))
                                                            - order_statistic(c, low)) for c in range(3)])
    stats = {"min": np.array([values[np.argmax(p)] for p in present]),
             "max": np.array([values[255 - np.argmax(p[::-1])] for p in present]),
             "mean": mean, "std": std}
    stats = {key: value.reshape(3, 1, 1) for key, value in stats.items()}
    stats["count"] = np.array([frames])
    stats.update((key, np.array(q).reshape(3, 1, 1)) for key, q in zip(QUANTILE_KEYS, quantiles, strict=True))
    return stats


def _pixel_counts(pngs: list[bytes]) -> np.ndarray:
    counts = np.zeros((3, 256), dtype=np.int64)
    for png in pngs:
        pixels = _downsample(png_bytes_to_image(png)).reshape(-1, 3)
        for channel in range(3):
            counts[channel] += np.bincount(pixels[:, channel], minlength=256)
    return counts


def aggregate_stats(per_episode: list[dict[str, dict[str, np.ndarray]]]) -> dict[str, dict[str, np.ndarray]]:
    """The dataset's statistics from its episodes', as lerobot aggregates them: means
    and variances weighted by count, min of mins, max of maxes, and for quantiles the
    envelope (the least of the episodes' q01..q50, the greatest of their q90, q99)."""
    out = {}
    for key in per_episode[0]:
        parts = [stats[key] for stats in per_episode]
        counts = np.array([p["count"][0] for p in parts], dtype=np.float64)
        means = np.stack([p["mean"] for p in parts])
        weights = counts.reshape(-1, *([1] * (means.ndim - 1)))
        total = counts.sum()
        mean = (means * weights).sum(0) / total
        variance = ((np.stack([p["std"] for p in parts]) ** 2 + (means - mean) ** 2) * weights).sum(0) / total
        merged = {"min": np.stack([p["min"] for p in parts]).min(0), "max": np.stack([p["max"] for p in parts]).max(0),
                  "mean": mean, "std": np.sqrt(variance), "count": np.array([int(total)])}
        for q in QUANTILE_KEYS:
            stacked = np.stack([p[q] for p in parts])
            merged[q] = stacked.min(0) if int(q[1:]) <= 50 else stacked.max(0)
        out[key] = merged
    return out


def _jsonable(stats: dict[str, dict[str, np.ndarray]]) -> dict:
    return {key: {name: value.tolist() for name, value in by_stat.items()} for key, by_stat in stats.items()}


# ---------------------------------------------------------------------------- writing


@dataclass(frozen=True)
class LeRobotExport:
    """What ``reflectvlm export-lerobot`` was asked to do."""

    data_dir: Path
    out_dir: Path
    overwrite: bool = False
    data_file_mb: float = 100.0  # a data file takes episodes until the next would pass this (arrow size)
    chunk_size: int = 1000  # files per chunk directory (LeRobot's default)

    def __post_init__(self) -> None:
        if not self.data_file_mb > 0:
            raise ValueError(f"data_file_mb must be > 0, got {self.data_file_mb}")
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1, got {self.chunk_size}")


@dataclass
class _Episode:
    table: pa.Table
    stats: dict[str, dict[str, np.ndarray]]


def _episode(episode: SourceEpisode, index: int, first: int, task_index: int, schema: pa.Schema,
             size: tuple[int, int]) -> _Episode:
    """One episode's frames (an arrow table of ``schema``) and statistics."""
    record, steps = episode.record, episode.record["steps"]
    total = len(steps)
    if total == 0:
        raise ValueError(f"{episode.path}: no steps; a LeRobot episode needs at least one frame")
    goal = _read_frame(episode.frames_dir / GOAL_FRAME, episode, size)
    frames = [_read_frame(episode.frames_dir / frame_name(t), episode, size) for t in range(total)]
    actions = [step["action"] for step in steps]
    labels = [step.get("expert_action", step["action"]) for step in steps]
    try:
        vectors = [encode_action(a) for a in actions]
        label_vectors = [encode_action(a) for a in labels]
    except ActionError as exc:
        raise ValueError(f"{episode.path}: {exc}") from exc
    success, last = bool(record.get("success")), [t == total - 1 for t in range(total)]
    columns = {
        IMAGE: [{"bytes": png, "path": None} for png in frames],
        GOAL_IMAGE: [{"bytes": goal, "path": None}] * total,
        "action": vectors,
        "expert_action": label_vectors,
        "text.action": actions,
        "text.expert_action": labels,
        "text.prompt": [propose_prompt(actions[:t], record["colors"]) for t in range(total)],
        "executed": [bool(step.get("executed", True)) for step in steps],
        "next.done": last,
        "next.success": [success and done for done in last],
        "timestamp": [t / FPS for t in range(total)],
        "frame_index": list(range(total)),
        "episode_index": [index] * total,
        "index": list(range(first, first + total)),
        "task_index": [task_index] * total,
    }
    table = pa.Table.from_pydict(columns, schema=schema)
    stats = {IMAGE: _image_stats(_pixel_counts(frames), total),
             GOAL_IMAGE: _image_stats(_pixel_counts([goal]) * total, total)}
    for key in schema.names:
        if key not in stats and schema.field(key).type != pa.string():
            stats[key] = _vector_stats(np.asarray(columns[key], dtype=np.float64).reshape(total, -1))
    return _Episode(table, stats)


class _DataFiles:
    """``data/chunk-CCC/file-FFF.parquet``: episodes appended, one row group each; a new
    file when the next episode would take the current one past the size limit."""

    def __init__(self, root: Path, schema: pa.Schema, limit_bytes: float, chunk_size: int):
        self.root, self.schema, self.limit, self.chunk_size = root, schema, limit_bytes, chunk_size
        self.chunk = self.file = 0
        self.size = 0
        self.writer: pq.ParquetWriter | None = None
        self.paths: list[str] = []

    def append(self, table: pa.Table) -> tuple[int, int]:
        if self.writer is not None and self.size + table.nbytes > self.limit:
            self.close()
            self.chunk, self.file = (self.chunk + 1, 0) if self.file == self.chunk_size - 1 else \
                (self.chunk, self.file + 1)
        if self.writer is None:
            relative = DATA_PATH.format(chunk_index=self.chunk, file_index=self.file)
            (self.root / relative).parent.mkdir(parents=True, exist_ok=True)
            self.writer = pq.ParquetWriter(self.root / relative, self.schema, compression="snappy")
            self.paths.append(relative)
            self.size = 0
        self.writer.write_table(table)
        self.size += table.nbytes
        return self.chunk, self.file

    def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            self.writer = None


def _write_tasks(path: Path, tasks: list[str]) -> None:
    """``tasks.parquet`` as lerobot reads it (``pandas.read_parquet``: the task is the
    index), written without pandas: the pandas metadata says which column is the index."""
    pandas = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                     "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "attributes": {},
    }
    schema = pa.schema([("task_index", pa.int64()), ("task", pa.string())], metadata={"pandas": json.dumps(pandas)})
    pq.write_table(pa.Table.from_pydict({"task_index": list(range(len(tasks))), "task": tasks}, schema=schema), path)


_CARD = """---
tags:
- LeRobot
- reflectvlm
task_categories:
- robotics
configs:
- config_name: default
  data_files: data/*/*.parquet
---

# ReflectVLM assembly episodes (LeRobot {version})

Exported by `reflectvlm export-lerobot` from a {kind}: {episodes} episodes ({successful} successful),
{frames} frames, {tasks} tasks, {width}x{height} RGB frames. One frame per step: `observation.image` is
the frame before the step, `observation.goal_image` the episode's goal; `action` is the executed action
as (verb, colour) indices (`meta/info.json` lists both vocabularies; colour -1 for `done`), `expert_action`
the expert's label, `text.*` the same as text and the propose prompt of the state. The task is the
instruction with the board's colours. See `meta/info.json` for every feature.
"""


def _write(staging: Path, kind: str, episodes: list[SourceEpisode], request: LeRobotExport, progress: bool) -> dict:
    first_goal = episodes[0].frames_dir / GOAL_FRAME
    size = png_size(_read_frame(first_goal, episodes[0], None))
    features = lerobot_features(height=size[1], width=size[0])
    schema = data_schema(features)
    files = _DataFiles(staging, schema, request.data_file_mb * 1024 * 1024, request.chunk_size)
    tasks: dict[str, int] = {}
    rows: list[dict] = []
    all_stats = []
    frames = 0
    try:
        for index, episode in enumerate(tqdm(episodes, desc="episodes", unit="ep", disable=not progress)):
            record = episode.record
            task = task_text(record["colors"])
            task_index = tasks.setdefault(task, len(tasks))
            built = _episode(episode, index, frames, task_index, schema, size)
            chunk, file = files.append(built.table)
            length = built.table.num_rows
            rows.append({
                "episode_index": index, "tasks": [task], "length": length,
                "data/chunk_index": chunk, "data/file_index": file,
                "dataset_from_index": frames, "dataset_to_index": frames + length,
                "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                **{f"stats/{key}/{name}": value.tolist() for key, by_stat in built.stats.items()
                   for name, value in by_stat.items()},
                "task_seed": int(record["task"]["seed"]), "init_seed": int(record["init_seed"]),
                "policy": str(record.get("policy", "")), "success": bool(record.get("success")),
                "source": episode.path.relative_to(request.data_dir).as_posix(),
            })
            all_stats.append(built.stats)
            frames += length
    finally:
        files.close()
    episodes_file = staging / EPISODES_PATH.format(chunk_index=0, file_index=0)
    episodes_file.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(rows), episodes_file, compression="snappy")
    _write_tasks(staging / TASKS_FILE, list(tasks))
    write_json(staging / STATS_FILE, _jsonable(aggregate_stats(all_stats)), indent=4)
    mb = request.data_file_mb
    info = {
        "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE, "total_episodes": len(episodes),
        "total_frames": frames, "total_tasks": len(tasks), "chunks_size": request.chunk_size,
        "data_files_size_in_mb": int(mb) if float(mb).is_integer() else mb, "video_files_size_in_mb": VIDEO_FILES_MB,
        "fps": FPS, "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": None,
        "features": features,
    }
    write_json(staging / INFO_FILE, info, indent=4)
    successful = sum(1 for e in episodes if e.record.get("success"))
    (staging / CARD_FILE).write_text(_CARD.format(version=CODEBASE_VERSION, kind=kind, episodes=len(episodes),
                                                  successful=successful, frames=frames, tasks=len(tasks),
                                                  width=size[0], height=size[1]))
    return {"kind": kind, "codebase_version": CODEBASE_VERSION, "episodes": len(episodes),
            "episodes_successful": successful, "frames": frames, "tasks": len(tasks), "data_files": files.paths,
            "image_shape": features[IMAGE]["shape"]}


def _check_out(data_dir: Path, out_dir: Path, overwrite: bool) -> None:
    data, out = data_dir.resolve(), out_dir.resolve()
    if out == data or out in data.parents:
        raise ValueError(f"--out {out_dir} holds DATA {data_dir}; name a directory outside it")
    if out_dir.exists() and not out_dir.is_dir():
        raise ValueError(f"--out {out_dir} exists and is not a directory")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise ValueError(f"--out {out_dir} exists and is not empty ({_what_is_there(out_dir)}); pass --overwrite "
                             "to replace it, or name a new directory")
        if not (out_dir / INFO_FILE).is_file():
            raise ValueError(f"--overwrite replaces a LeRobot dataset only, and {out_dir} has no {INFO_FILE} (it holds "
                             f"{_what_is_there(out_dir)}); name a new directory")


def export_lerobot(request: LeRobotExport, progress: bool = True) -> dict:
    """Write DATA's episodes as a LeRobot dataset at OUT; returns a summary. It is built
    in a sibling directory, then renamed to OUT (a previous dataset there is replaced
    only with ``overwrite``): a failed export leaves OUT as it was."""
    data_dir, out_dir = Path(request.data_dir), Path(request.out_dir)
    kind, episodes = find_episodes(data_dir)
    _check_out(data_dir, out_dir, request.overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    staging = out_dir.parent / f".{out_dir.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        summary = _write(staging, kind, episodes, request, progress)
        if out_dir.is_dir() and not any(out_dir.iterdir()):
            out_dir.rmdir()
        old = out_dir.parent / f".{out_dir.name}.old-{os.getpid()}"
        if out_dir.exists():
            out_dir.rename(old)
        staging.rename(out_dir)
        shutil.rmtree(old, ignore_errors=True)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return {**summary, "source": str(data_dir), "out": str(out_dir)}
