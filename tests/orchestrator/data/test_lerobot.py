"""The LeRobot export of collected data: a real (noisy-expert) collection and DAgger
rollouts exported, read back with ``datasets`` and pyarrow the way lerobot reads them
(codebase v3.0), every feature checked against meta/info.json, and the round trip
checked against the episode records and frames; its refusals."""

from __future__ import annotations

import io
import json
from pathlib import Path

import datasets
import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest
from PIL import Image

from orchestrator.cli import main
from orchestrator.data.lerobot import (
    ACTION_VERBS,
    CODEBASE_VERSION,
    FPS,
    NO_COLOR,
    QUANTILE_KEYS,
    decode_action,
    encode_action,
    task_text,
)
from services.common.actions import COLORS, legal_actions
from services.vlm_server.prompts import propose_prompt
from tests.orchestrator.dagger_helpers import expert_rollout

COLLECT = ["collect", "--tasks", "seeds:3-4", "--inits", "1", "--image-size", "64", "--max-steps", "12",
           "--workers", "1", "--quiet", "--policy", "noisy-expert", "--noise", "0.5"]


def export(data: Path, out: Path, *extra: str) -> None:
    assert main(["export-lerobot", str(data), "--out", str(out), "--quiet", *extra]) == 0


@pytest.fixture(scope="module")
def collected(tmp_path_factory) -> Path:
    data = tmp_path_factory.mktemp("collect")
    assert main([*COLLECT, "--out", str(data)]) == 0
    return data


@pytest.fixture(scope="module")
def exported(collected, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("export") / "lerobot"
    export(collected, out)
    return out


def records(data: Path) -> list[dict]:
    """The episode records in export order (task seed, init seed)."""
    eps = [json.loads(p.read_text()) for p in (data / "episodes").glob("*.json")]
    return sorted(eps, key=lambda e: (e["task"]["seed"], e["init_seed"]))


def info_of(out: Path) -> dict:
    return json.loads((out / "meta" / "info.json").read_text())


def hf_features(info: dict) -> datasets.Features:
    """info.json's features as lerobot turns them into ``datasets`` features
    (``get_hf_features_from_features``: image, a scalar for shape (1,), a fixed-length list)."""
    out = {}
    for key, ft in info["features"].items():
        if ft["dtype"] == "image":
            out[key] = datasets.Image()
        elif ft["shape"] == [1]:
            out[key] = datasets.Value(ft["dtype"])
        else:
            out[key] = datasets.Sequence(length=ft["shape"][0], feature=datasets.Value(ft["dtype"]))
    return datasets.Features(out)


def data_files(out: Path) -> list[str]:
    return [str(p) for p in sorted((out / "data").glob("*/*.parquet"))]


def frames_of(out: Path, tmp_path: Path, decode: bool = True) -> datasets.Dataset:
    """The frames as lerobot loads them (``Dataset.from_parquet`` with info.json's features)."""
    features = hf_features(info_of(out))
    if not decode:
        for key, feature in features.items():
            if isinstance(feature, datasets.Image):
                features[key] = datasets.Image(decode=False)
    return datasets.Dataset.from_parquet(data_files(out), features=features, cache_dir=str(tmp_path / "cache"))


def episodes_of(out: Path) -> list[dict]:
    return pq.read_table(out / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pylist()


def test_layout_and_info(exported, collected):
    info = info_of(exported)
    eps = records(collected)
    assert info["codebase_version"] == CODEBASE_VERSION == "v3.0" and info["fps"] == FPS
    assert info["total_episodes"] == len(eps) == 2
    assert info["total_frames"] == sum(len(e["steps"]) for e in eps)
    assert info["total_tasks"] == len({task_text(e["colors"]) for e in eps})
    assert info["splits"] == {"train": "0:2"} and info["video_path"] is None
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["chunks_size"] == 1000 and info["data_files_size_in_mb"] == 100
    files = sorted(str(p.relative_to(exported)) for p in exported.rglob("*") if p.is_file())
    assert files == ["README.md", "data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    features = info["features"]
    assert list(features)[-5:] == ["timestamp", "frame_index", "episode_index", "index", "task_index"]
    assert features["observation.image"] == features["observation.goal_image"] == {
        "dtype": "image", "shape": [64, 64, 3], "names": ["height", "width", "channels"]}
    assert features["action"]["shape"] == [2] and features["action"]["names"] == ["verb", "color"]
    assert features["action"]["info"] == {"verb": list(ACTION_VERBS), "color": list(COLORS), "no_color": NO_COLOR}
    assert "LeRobot" in (exported / "README.md").read_text()


def test_every_feature_loads_as_info_says(exported, tmp_path):
    info = info_of(exported)
    features = info["features"]
    plain = datasets.load_dataset("parquet", data_files=data_files(exported), split="train",
                                  cache_dir=str(tmp_path / "plain"))
    assert list(plain.features) == list(features)  # the parquet's own schema names every feature, in order
    assert plain.features == hf_features(info)  # ... with the types lerobot derives from info.json
    ds = frames_of(exported, tmp_path)
    assert len(ds) == info["total_frames"]
    numpy_dtypes = {"int64": np.int64, "float32": np.float32, "bool": np.bool_}
    for row in ds:
        for key, ft in features.items():
            value = row[key]
            if ft["dtype"] == "image":
                assert isinstance(value, Image.Image) and value.mode == "RGB"
                assert list(np.asarray(value).shape) == ft["shape"], key
            elif ft["dtype"] == "string":
                assert isinstance(value, str), key
            else:
                array = np.asarray(value, dtype=numpy_dtypes[ft["dtype"]])
                assert list(np.atleast_1d(array).shape) == ft["shape"], key
    for path in data_files(exported):  # one row group per episode
        table = pq.read_table(path)
        assert pq.ParquetFile(path).num_row_groups == len(set(table.column("episode_index").to_pylist()))


def test_round_trip_keeps_episodes_actions_and_frames(exported, collected, tmp_path):
    eps = records(collected)
    ds = frames_of(exported, tmp_path, decode=False)
    meta = episodes_of(exported)
    tasks = pd.read_parquet(exported / "meta" / "tasks.parquet")  # as lerobot's load_tasks reads it
    assert tasks.index.name == "task" and list(tasks["task_index"]) == list(range(len(tasks)))
    assert [m["episode_index"] for m in meta] == list(range(len(eps)))
    assert ds["index"] == list(range(len(ds)))
    assert sum(1 for s in ds["next.done"] if s) == len(eps)
    for index, (episode, row) in enumerate(zip(eps, meta, strict=True)):
        steps, name = episode["steps"], f"{episode['task']['seed']}_{episode['init_seed']}"
        frames = ds.select(range(row["dataset_from_index"], row["dataset_to_index"]))
        assert row["length"] == len(frames) == len(steps) and row["source"] == f"episodes/{name}.json"
        assert (row["task_seed"], row["init_seed"], row["success"]) == (episode["task"]["seed"], 0, episode["success"])
        assert (row["data/chunk_index"], row["data/file_index"]) == (0, 0)
        assert frames["episode_index"] == [index] * len(steps) and frames["frame_index"] == list(range(len(steps)))
        assert frames["timestamp"] == [t / FPS for t in range(len(steps))]
        actions = [s["action"] for s in steps]
        assert frames["text.action"] == actions
        assert frames["text.expert_action"] == [s["expert_action"] for s in steps]
        assert [decode_action(v) for v in frames["action"]] == actions
        assert [decode_action(v) for v in frames["expert_action"]] == [s["expert_action"] for s in steps]
        assert frames["executed"] == [s["executed"] for s in steps]
        assert frames["text.prompt"] == [propose_prompt(actions[:t], episode["colors"]) for t in range(len(steps))]
        assert frames["next.success"] == [episode["success"] and t == len(steps) - 1 for t in range(len(steps))]
        task = task_text(episode["colors"])
        assert row["tasks"] == [task] and set(frames["task_index"]) == {int(tasks.loc[task, "task_index"])}
        goal = (collected / "frames" / name / "goal.png").read_bytes()
        for t, (image, goal_image) in enumerate(zip(frames["observation.image"], frames["observation.goal_image"],
                                                    strict=True)):
            collected_frame = (collected / "frames" / name / f"{t:03d}.png").read_bytes()
            assert image["bytes"] == collected_frame and goal_image["bytes"] == goal  # the PNGs as collected
    decoded = frames_of(exported, tmp_path)[0]["observation.image"]
    first = Image.open(io.BytesIO((collected / "frames" / "3_0" / "000.png").read_bytes()))
    assert np.array_equal(np.asarray(decoded), np.asarray(first))
    off_path = [s for e in eps for s in e["steps"] if s["action"] != s["expert_action"]]
    assert off_path, "noise 0.5 must make some executed actions differ from the expert's labels"


def test_stats_cover_every_numeric_feature(exported, tmp_path):
    info = info_of(exported)
    stats = json.loads((exported / "meta" / "stats.json").read_text())
    numeric = [k for k, ft in info["features"].items() if ft["dtype"] != "string"]
    assert list(stats) == numeric
    ds = frames_of(exported, tmp_path)
    total = info["total_frames"]
    for key in numeric:
        assert set(stats[key]) == {"min", "max", "mean", "std", "count", *QUANTILE_KEYS}
        assert stats[key]["count"] == [total]
    for key in ("observation.image", "observation.goal_image"):
        assert np.asarray(stats[key]["mean"]).shape == (3, 1, 1)  # per channel, in [0, 1]
        pixels = np.stack([np.asarray(image) for image in ds[key]]).reshape(-1, 3) / 255.0
        assert np.allclose(np.asarray(stats[key]["min"]).ravel(), pixels.min(0))
        assert np.allclose(np.asarray(stats[key]["max"]).ravel(), pixels.max(0))
        assert np.allclose(np.asarray(stats[key]["mean"]).ravel(), pixels.mean(0))
        assert np.allclose(np.asarray(stats[key]["std"]).ravel(), pixels.std(0))
    actions = np.asarray(ds["action"], dtype=np.float64)
    assert stats["action"]["min"] == actions.min(0).tolist() and stats["action"]["max"] == actions.max(0).tolist()
    assert np.allclose(stats["index"]["mean"], [(total - 1) / 2]) and np.allclose(stats["action"]["mean"],
                                                                                    actions.mean(0))
    per_episode = episodes_of(exported)[0]
    assert per_episode["stats/action/count"] == [per_episode["length"]]
    assert np.asarray(per_episode["stats/observation.image/q50"]).shape == (3, 1, 1)


def test_the_same_input_gives_the_same_bytes_and_small_files_split_episodes(exported, collected, tmp_path):
    again = tmp_path / "again"
    export(collected, again)
    for path in exported.rglob("*"):
        if path.is_file():
            assert (again / path.relative_to(exported)).read_bytes() == path.read_bytes(), path
    small = tmp_path / "small"
    export(collected, small, "--data-file-mb", "0.001", "--chunk-size", "1")  # ~1 KB: one episode a file
    assert [str(Path(p).relative_to(small)) for p in data_files(small)] == \
        ["data/chunk-000/file-000.parquet", "data/chunk-001/file-000.parquet"]
    meta = episodes_of(small)
    assert [(m["data/chunk_index"], m["data/file_index"]) for m in meta] == [(0, 0), (1, 0)]
    assert info_of(small)["data_files_size_in_mb"] == 0.001 and info_of(small)["chunks_size"] == 1
    split, whole = frames_of(small, tmp_path, decode=False), frames_of(exported, tmp_path, decode=False)
    assert split.to_list() == whole.to_list()


def test_a_dagger_run_exports_every_iterations_rollouts_in_order(tmp_path):
    run = tmp_path / "run"
    expert_rollout(run / "iter_2" / "rollouts", 3, iteration=2, max_steps=4)
    expert_rollout(run / "iter_1" / "rollouts", 4, max_steps=4)
    expert_rollout(run / "iter_1" / "rollouts", 3, max_steps=4)
    (run / "iter_1" / "rollouts" / ".staging-t5_s0-1-abc" / "episodes").mkdir(parents=True)  # a killed delivery
    (run / "iter_1" / "dataset").mkdir()  # LLaVA copies, not episodes
    out = tmp_path / "out"
    export(run, out)
    meta = episodes_of(out)
    assert [m["source"] for m in meta] == ["iter_1/rollouts/t3_s0/episodes/3_0.json",
                                           "iter_1/rollouts/t4_s0/episodes/4_0.json",
                                           "iter_2/rollouts/t3_s0/episodes/3_0.json"]
    assert all(m["policy"] == "dagger(p=0.0)" for m in meta)
    ds = frames_of(out, tmp_path, decode=False)
    first = json.loads((run / "iter_1" / "rollouts" / "t3_s0" / "episodes" / "3_0.json").read_text())
    assert ds["text.action"][:len(first["steps"])] == [s["action"] for s in first["steps"]]
    assert info_of(out)["total_frames"] == len(ds) == sum(m["length"] for m in meta)
    one = tmp_path / "one"  # an iteration, and one job, export on their own
    export(run / "iter_1", one)
    assert [m["source"] for m in episodes_of(one)] == ["rollouts/t3_s0/episodes/3_0.json",
                                                       "rollouts/t4_s0/episodes/4_0.json"]
    export(run / "iter_2" / "rollouts" / "t3_s0", tmp_path / "job")
    assert [m["source"] for m in episodes_of(tmp_path / "job")] == ["episodes/3_0.json"]


def test_actions_encode_through_the_one_grammar():
    for text in legal_actions(COLORS):
        assert decode_action(encode_action(text)) == text
    assert encode_action("done") == [ACTION_VERBS.index("done"), NO_COLOR]
    assert encode_action("pick up red") == [0, COLORS.index("red")]


def test_refusals_say_what_was_expected(exported, collected, tmp_path):
    (tmp_path / "notdata").mkdir()
    (tmp_path / "notdata" / "notes.txt").write_text("hi")
    with pytest.raises(SystemExit, match=r"no episode records; expected collected data: .*found: notes\.txt"):
        main(["export-lerobot", str(tmp_path / "notdata"), "--out", str(tmp_path / "x")])
    (tmp_path / "exported-run" / "iter_1").mkdir(parents=True)  # what dagger-export keeps: no rollouts
    with pytest.raises(SystemExit, match="found: iter_1/ .*a `dagger-export` copy keeps none"):
        main(["export-lerobot", str(tmp_path / "exported-run"), "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match="is not a directory; expected collected data"):
        main(["export-lerobot", str(tmp_path / "missing"), "--out", str(tmp_path / "x")])
    with pytest.raises(SystemExit, match=r"exists and is not empty .*pass --overwrite"):
        main(["export-lerobot", str(collected), "--out", str(exported)])
    with pytest.raises(SystemExit, match=r"--overwrite replaces a LeRobot dataset only, .* has no meta/info\.json"):
        main(["export-lerobot", str(collected), "--out", str(tmp_path / "notdata"), "--overwrite"])
    with pytest.raises(SystemExit, match="holds DATA"):
        main(["export-lerobot", str(collected), "--out", str(collected), "--overwrite"])
    assert (tmp_path / "notdata" / "notes.txt").read_text() == "hi"

    redo = tmp_path / "redo"
    export(collected, redo)
    (redo / "stale.txt").write_text("old")
    export(collected, redo, "--overwrite")
    assert not (redo / "stale.txt").exists() and info_of(redo)["total_episodes"] == 2
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no staging left behind

    bad = tmp_path / "bad"
    (bad / "episodes").mkdir(parents=True)
    (bad / "frames" / "1_0").mkdir(parents=True)
    png = (collected / "frames" / "3_0" / "000.png").read_bytes()
    for file in ("goal.png", "000.png"):
        (bad / "frames" / "1_0" / file).write_bytes(png)
    record = {"task": {"seed": 1}, "init_seed": 0, "colors": ["red"], "success": False,
              "steps": [{"t": 0, "action": "pick up red"}, {"t": 1, "action": "fly red"}]}
    (bad / "episodes" / "1_0.json").write_text(json.dumps(record))
    with pytest.raises(SystemExit, match=r"frame .*001\.png is missing"):
        main(["export-lerobot", str(bad), "--out", str(tmp_path / "y")])
    (bad / "frames" / "1_0" / "001.png").write_bytes(png)
    with pytest.raises(SystemExit, match=r"1_0\.json: unknown action 'fly red'"):
        main(["export-lerobot", str(bad), "--out", str(tmp_path / "y")])
    assert not (tmp_path / "y").exists()
