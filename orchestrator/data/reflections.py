"""Counterfactual reflection examples (issue 17): at states of a collected dataset, the
plans the policy itself would imagine, started from each of its K best first actions,
beside the futures the simulator gives them, every one labelled with the expert's
action at that state.

The paper relabels each rollout once (Fig. 2): the plan is what was executed, so on an
expert's trajectory the answer is always the plan's first action, and a policy's own
rollout shows one plan per state. At test time (Algorithm 2) the reflection judges the
plan the policy imagines from its proposal, right or wrong; here every state shows K of
them, the right first action beside wrong ones, so the reflection learns to tell them
apart by the future they lead to. With ``propose`` each chosen state also gives a propose
example labelled with the expert's action (DAgger at those states, paper Algorithm 1), so
training on the reflection examples of a closed loop's states need not starve the proposal.
The plans are imagined exactly as ``reflect-sim --avoid-refused`` imagines them
(:meth:`orchestrator.planners.vlm.ReflectivePlanner.imagine_plan` on a simulator fork),
so the examples are what the reflection is asked at test time.

States are replayed from the source episodes (the same task, init seed and executed
actions give the same state). The source is a collected dataset (its ``episodes/``,
labelled by the expert at collection) or an evaluation's run directory (its
``results.jsonl``: the closed loop's own states, e.g. of ``reflect-sim``, where the
expert labels each chosen state during the replay). Layout::

    OUT/units/{task}_{init}_t{t}.json   the K examples of one state, written last (atomically)
    OUT/frames/{task}_{init}_t{t}/      goal.png, obs.png, future_{k}.png
    OUT/episodes/{task}_{init}.json     the source record (the perception labels of its steps)
    OUT/llava.json, OUT/manifest.json   built from every unit at the end

A rerun skips the states whose unit exists, so a stopped run resumes.
"""

from __future__ import annotations

import json
import random
import shutil
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from services.common.files import write_atomic
from services.common.schemas import TaskSpec
from services.vlm_server.prompts import HISTORY_LENGTH, propose_prompt, reflect_prompt

from ..clients import PolicyClient, SimClient
from ..evaluate import RESULTS as RESULTS_FILE
from ..evaluate import load_results
from ..planners.base import Observation, refused_after
from ..planners.vlm import DEFAULT_HORIZON, ReflectivePlanner, SimImagination, Timer, propose_request, ranked_firsts
from .episodes import EPISODES_DIR, FRAMES_DIR
from .files import png_bytes, write_json
from .relabel import LLAVA_FILE, llava_row, load_episodes

UNITS_DIR = "units"
MANIFEST_FILE = "manifest.json"


@dataclass(frozen=True)
class ReflectionRequest:
    source: Path  # a collected dataset (episodes/) or an evaluation run directory (results.jsonl)
    out_dir: Path
    states: int  # how many states of the source to use (drawn with ``seed``)
    candidates: int = 3  # first actions per state: the policy's best ones not refused there
    horizon: int = DEFAULT_HORIZON
    seed: int = 0
    # the share of the states whose best first action is already right that are kept: the
    # states where the proposal is wrong are the ones reflection has to fix (hard examples)
    keep_right: float = 1.0
    # also a propose example (the expert's action) at every chosen state, kept or not for reflection
    propose: bool = False

    def __post_init__(self) -> None:
        if self.states < 1:
            raise ValueError(f"--states must be >= 1, got {self.states}")
        if self.candidates < 1:
            raise ValueError(f"--candidates must be >= 1, got {self.candidates}")
        if self.horizon < 1:
            raise ValueError(f"--horizon must be >= 1, got {self.horizon}")
        if not 0.0 <= self.keep_right <= 1.0:
            raise ValueError(f"--keep-right must be in [0, 1], got {self.keep_right}")
        source = Path(self.source)
        if not (source / EPISODES_DIR).is_dir() and not (source / RESULTS_FILE).is_file():
            raise ValueError(f"--source must be a collected dataset directory with {EPISODES_DIR}/ or an evaluation "
                             f"run directory with {RESULTS_FILE}, got {self.source}")


def source_records(source: Path) -> list[dict]:
    """The episode records of ``source``, sorted by (task seed, init seed): a collected
    dataset's ``episodes/``, else the completed episodes of an evaluation's
    ``results.jsonl`` (one mode's: the same board in two modes is two different episodes)."""
    source = Path(source)
    if (source / EPISODES_DIR).is_dir():
        return [stored.record for stored in load_episodes(source)]
    records = [r for r in load_results(source).values() if r.get("status") == "completed"]
    modes = sorted({str(r.get("mode")) for r in records})
    if len(modes) > 1:
        raise ValueError(f"{source / RESULTS_FILE} holds the episodes of several modes ({', '.join(modes)}); "
                         "expected one: evaluate one mode per run directory")
    for record in records:  # an evaluation numbers its steps by "index"
        if any(step.get("index") != i or "action" not in step for i, step in enumerate(record["steps"])):
            raise ValueError(f"{source / RESULTS_FILE}: an episode of task {record['task']} init seed "
                             f"{record['init_seed']} has steps without index/action in order")
        record["steps"] = [{"t": step["index"], "action": step["action"]} for step in record["steps"]]
    return sorted(records, key=lambda r: (int(r["task"]["seed"]), int(r["init_seed"])))


def unit_name(task: int, init_seed: int, t: int) -> str:
    return f"{task}_{init_seed}_t{t:03d}"


def chosen_states(request: ReflectionRequest) -> list[tuple[dict, int]]:
    """(episode record, step) of the states used: ``states`` of all the source's steps,
    drawn with ``seed``, in (task, init seed, step) order."""
    everything = [(record, t) for record in source_records(request.source) for t in range(len(record["steps"]))]
    rng = random.Random(request.seed)
    picked = rng.sample(range(len(everything)), min(request.states, len(everything)))
    return [everything[i] for i in sorted(picked)]


def first_actions(policy: PolicyClient, obs: Observation, k: int) -> list[str]:
    """The policy's k best actions at ``obs`` that the simulator has not refused there
    (the first is what ``propose`` would execute)."""
    return ranked_firsts(policy.propose(propose_request(obs, obs.image, obs.history)), obs.refused, k)


def state_examples(sim: SimClient, policy: PolicyClient, planner: ReflectivePlanner, record: dict,
                   steps: list[int], request: ReflectionRequest, out_dir: Path) -> int:
    """Replays one source episode and writes the unit of each of its ``steps`` not yet
    written; returns the number of units written."""
    task = TaskSpec(**record["task"])
    init_seed = int(record["init_seed"])
    size = tuple(record.get("image_size") or (224, 224))
    actions = [s["action"] for s in record["steps"]]
    todo = [t for t in steps if not (out_dir / UNITS_DIR / f"{unit_name(task.seed, init_seed, t)}.json").exists()]
    if not todo:
        return 0
    reset = sim.reset(task, init_seed, size)
    state, image, refused = reset.state, reset.image, []
    written = 0
    for t in range(max(todo) + 1):
        if t in todo:
            history = actions[max(0, t - HISTORY_LENGTH):t]
            obs = Observation(task, init_seed, state, reset.goal_image, image, history, list(reset.colors), t,
                              list(refused))
            step = record["steps"][t]
            if "expert_action" in step:
                label, acceptable = step["expert_action"], list(step.get("acceptable", [step["expert_action"]]))
            else:  # an evaluation's step: the expert labels the replayed state
                expert = sim.expert(task, state)
                label, acceptable = expert.action, list(expert.acceptable or [expert.action])
            write_unit(policy, planner, obs, label, acceptable, request, out_dir)
            written += 1
        result = sim.step(task, state, actions[t], size)
        refused = refused_after(refused, actions[t], result.executed)
        state, image = result.state, result.image
    return written


def write_unit(policy: PolicyClient, planner: ReflectivePlanner, obs: Observation, label: str,
               acceptable: list[str], request: ReflectionRequest, out_dir: Path) -> None:
    name = unit_name(obs.task.seed, obs.init_seed, obs.step)
    frames = out_dir / FRAMES_DIR / name
    shutil.rmtree(frames, ignore_errors=True)  # leftovers of a cut run
    firsts = first_actions(policy, obs, request.candidates)
    firsts_right = firsts[0] in acceptable  # what propose would have executed here was right
    rows = []
    keep = random.Random(f"{request.seed}-{name}").random() < request.keep_right
    if firsts_right and not keep:  # no reflect examples: decided, and skipped on a rerun
        firsts = []
    rel = f"{FRAMES_DIR}/{name}"
    common = {"task": obs.task.seed, "init_seed": obs.init_seed, "t": obs.step, "acceptable": acceptable}
    if firsts or request.propose:
        frames.mkdir(parents=True)
        (frames / "goal.png").write_bytes(png_bytes(obs.goal_image))
        (frames / "obs.png").write_bytes(png_bytes(obs.image))
    if request.propose:
        rows.append(llava_row(f"{name}_propose", [f"{rel}/goal.png", f"{rel}/obs.png"],
                              propose_prompt(obs.history, obs.colors), label, "propose", **common,
                              first_right=firsts_right))
    for k, first in enumerate(firsts):
        plan, future = planner.imagine_plan(obs, first, Timer(), {})
        (frames / f"future_{k}.png").write_bytes(png_bytes(future))
        rows.append(llava_row(f"{name}_c{k}_reflect", [f"{rel}/goal.png", f"{rel}/obs.png", f"{rel}/future_{k}.png"],
                              reflect_prompt(obs.history, plan, obs.colors), label, "reflect", **common,
                              candidate_rank=k, first_right=first in acceptable))
    write_atomic(out_dir / UNITS_DIR / f"{name}.json", json.dumps(rows).encode())


def build_dataset(out_dir: Path) -> list[dict]:
    rows = []
    for path in sorted((out_dir / UNITS_DIR).glob("*.json")):
        rows.extend(json.loads(path.read_text()))
    return rows


def collect_reflections(request: ReflectionRequest, sim: SimClient, policy: PolicyClient, model_version: str = "",
                        progress: bool = True, stop: threading.Event | None = None) -> dict[str, Any]:
    """Writes the units of every chosen state not yet written, then ``llava.json`` and the
    manifest over all units; returns the manifest. With ``stop`` set, no new episode is
    replayed (the units written stay; a rerun goes on)."""
    from tqdm import tqdm

    out_dir = Path(request.out_dir)
    (out_dir / UNITS_DIR).mkdir(parents=True, exist_ok=True)
    (out_dir / EPISODES_DIR).mkdir(exist_ok=True)
    planner = ReflectivePlanner(policy, SimImagination(sim), request.horizon, avoid_refused=True)
    by_episode: dict[tuple[int, int], tuple[dict, list[int]]] = {}
    for record, t in chosen_states(request):
        key = (int(record["task"]["seed"]), int(record["init_seed"]))
        by_episode.setdefault(key, (record, []))[1].append(t)
    started = time.perf_counter()
    written = 0
    bar = tqdm(total=sum(len(ts) for _, ts in by_episode.values()), desc="states", unit="state", disable=not progress)
    for (task, init), (record, steps) in sorted(by_episode.items()):
        if stop is not None and stop.is_set():
            break
        source = Path(request.source) / EPISODES_DIR / f"{task}_{init}.json"
        if source.exists():
            shutil.copyfile(source, out_dir / EPISODES_DIR / source.name)  # the perception labels of its steps
        written += state_examples(sim, policy, planner, record, steps, request, out_dir)
        bar.update(len(steps))
    bar.close()
    rows = build_dataset(out_dir)
    write_json(out_dir / LLAVA_FILE, rows)
    wall = time.perf_counter() - started
    reflect = [r for r in rows if r["kind"] == "reflect"]
    proposed = [r for r in rows if r["kind"] == "propose"]
    manifest = {
        "source": str(request.source), "states_asked": request.states, "candidates": request.candidates,
        "horizon": request.horizon, "seed": request.seed, "keep_right": request.keep_right,
        "propose": request.propose, "policy_version": model_version,
        "states": len({(r["task"], r["init_seed"], r["t"]) for r in reflect}), "examples": len(reflect),
        "first_right": sum(r["first_right"] for r in reflect),
        "by_rank": {str(k): {"examples": sum(r["candidate_rank"] == k for r in reflect),
                             "first_right": sum(r["first_right"] for r in reflect if r["candidate_rank"] == k)}
                    for k in range(request.candidates)},
        # one per chosen state written with propose; first_right: the policy's own proposal was right
        "propose_examples": len(proposed), "propose_first_right": sum(r["first_right"] for r in proposed),
        "run": {"states_new": written, "wall_s": round(wall, 2),
                "states_per_s": round(written / wall, 3) if wall > 0 else None,
                "stopped": bool(stop is not None and stop.is_set())},
    }
    write_json(out_dir / MANIFEST_FILE, manifest)
    return manifest
