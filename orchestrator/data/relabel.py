"""Relabelling (paper section 4.1 and Fig. 2; pure: files only, no MuJoCo): every step t
of every stored episode gives two LLaVA conversation examples, both labelled with the
expert action a*_t:

- propose: images (goal, frame t), the last ``HISTORY_LENGTH`` actions before t;
- reflect: images (goal, frame t, frame min(t+H, T)), the plan a_t .. a_{t+H-1}
  actually executed (truncated at the episode end, T = number of steps).

Frame t is the observation the policy saw before action t, so frame min(t+H, T) is
the one after the plan's last action.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from services.vlm_server.prompts import HISTORY_LENGTH, propose_prompt, reflect_prompt

from ..planners.vlm import DEFAULT_HORIZON
from .episodes import EPISODES_DIR, FRAMES_DIR, GOAL_FRAME, frame_name

LLAVA_FILE = "llava.json"
KINDS = ("propose", "reflect")


class EpisodeFormatError(ValueError):
    """An episode JSON that cannot be relabeled; the message names the file and what was expected."""


_REQUIRED_EPISODE_KEYS = ("task", "init_seed", "colors", "steps")
_REQUIRED_STEP_KEYS = ("t", "action")


@dataclass(frozen=True)
class StoredEpisode:
    path: Path
    record: dict


def load_episodes(out_dir: Path) -> list[StoredEpisode]:
    """Every complete episode record under ``out_dir/episodes``, sorted by (task seed, init seed)."""
    episodes = []
    for path in (Path(out_dir) / EPISODES_DIR).glob("*.json"):
        try:
            episode = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise EpisodeFormatError(f"{path}: not valid JSON ({exc}); delete it to recollect the episode") from exc
        missing = [k for k in _REQUIRED_EPISODE_KEYS if k not in episode]
        if missing:
            raise EpisodeFormatError(f"{path}: missing {', '.join(missing)}; an episode record needs "
                                     f"{', '.join(_REQUIRED_EPISODE_KEYS)}")
        for index, step in enumerate(episode["steps"]):
            missing = [k for k in _REQUIRED_STEP_KEYS if k not in step]
            if missing or step["t"] != index:
                raise EpisodeFormatError(f"{path}: step {index} must have t={index} and an action, got {step}")
        episodes.append(StoredEpisode(path, episode))
    episodes.sort(key=lambda e: (int(e.record["task"]["seed"]), int(e.record["init_seed"])))
    return episodes


def _frames_dir(episode: dict) -> str:
    return episode.get("frames_dir") or f"{FRAMES_DIR}/{episode['task']['seed']}_{episode['init_seed']}"


def llava_row(example_id: str, images: list[str], prompt: str, answer: str, kind: str, **fields) -> dict:
    """One training example in the LLaVA layout train-vlm reads, with its own ``fields``."""
    return {"id": example_id, "image": images,
            "conversations": [{"from": "human", "value": prompt}, {"from": "gpt", "value": answer}],
            "kind": kind, **fields}


def episode_examples(episode: dict, horizon: int) -> list[dict]:
    """The propose and reflect examples of one episode (paper Fig. 2), in step order."""
    frames = _frames_dir(episode)
    goal = f"{frames}/{GOAL_FRAME}"
    steps = episode["steps"]
    actions = [s["action"] for s in steps]  # what was executed: history and plans
    total = len(steps)
    seed, init = int(episode["task"]["seed"]), int(episode["init_seed"])
    examples = []
    for t, step in enumerate(steps):
        label = step.get("expert_action", step["action"])  # a*_t
        history = actions[max(0, t - HISTORY_LENGTH):t]
        plan = actions[t:t + horizon]
        future = min(t + horizon, total)
        common = {"task": seed, "init_seed": init, "t": t, "acceptable": list(step.get("acceptable", [label]))}
        for kind, images, prompt in (
            ("propose", [goal, f"{frames}/{frame_name(t)}"], propose_prompt(history, episode["colors"])),
            ("reflect", [goal, f"{frames}/{frame_name(t)}", f"{frames}/{frame_name(future)}"],
             reflect_prompt(history, plan, episode["colors"])),
        ):
            examples.append(llava_row(f"{seed}_{init}_t{t:03d}_{kind}", images, prompt, label, kind, **common))
    return examples


def _check_frames(out_dir: Path, stored: StoredEpisode, examples: list[dict]) -> None:
    episode = stored.record
    for path in sorted({p for ex in examples for p in ex["image"]}):
        if not (out_dir / path).is_file():
            total = len(episode["steps"])
            raise FileNotFoundError(
                f"{stored.path}: frame {out_dir / path} is missing; expected {total + 2} frames "
                f"({GOAL_FRAME}, {frame_name(0)}..{frame_name(total)}) in {out_dir / _frames_dir(episode)}; "
                "delete the episode JSON to recollect it")


def build_llava_dataset(out_dir: Path, horizon: int = DEFAULT_HORIZON) -> list[dict]:
    """LLaVA conversation examples from every episode JSON in ``out_dir``: deterministic
    (episodes sorted by task and init seed, steps in order, propose before reflect).
    Image paths are relative to ``out_dir``; every one is checked to exist."""
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    out_dir = Path(out_dir)
    examples = []
    for stored in load_episodes(out_dir):
        mine = episode_examples(stored.record, horizon)
        _check_frames(out_dir, stored, mine)
        examples.extend(mine)
    return examples
