"""Can it plan from what it sees? (issue 17 exploration)

Scores a fixed rule on held-out propose states, with each piece's true facts (in
the board, held, upright) and the goal tops either true (from the generator) or read
by a board-heights checkpoint's height reader off the episode's goal frame. The rule
is what the goal's height order allows without knowing which pairs are related:

- holding nothing: pick up the piece not in the board whose top is lowest (always
  ready with the true tops);
- holding a piece on its side: reorient it;
- holding it upright: insert it when no piece still out has a lower top, else put it
  down.

So the gap between the two columns is what the reader's errors cost the plan, and
the gap to 100 % is what the rule cannot see (the removal regime, unrelated pairs).

    python scripts/probe_planning.py --checkpoint runs/vision-heights-10k --data data/heldout --states 2000
"""

from __future__ import annotations

import argparse
from collections import Counter

import torch

from services.common.actions import COLORS, parse_action
from services.sim_worker.assembly.tasksets import is_held_out
from services.vlm_server.model import VLMPolicy
from services.vlm_server.perception import pick_up_regime, state_labels
from services.vlm_server.train import FrameCache, load_examples


def rule(label, tops: dict[str, float]) -> str:
    out = [c for c in label.colors if not label.facts[c]["at_goal"] and not label.facts[c]["held"]]
    held = [c for c in label.colors if label.facts[c]["held"]]
    if not held:
        return f"pick up {min(out, key=lambda c: tops.get(c, 99.0))}" if out else "done"
    piece = held[0]
    if not label.facts[piece]["upright"]:
        return f"reorient {piece}"
    lower_out = [c for c in out if tops.get(c, 99.0) < tops.get(piece, 99.0)]
    return f"put down {piece}" if lower_out else f"insert {piece}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True, help="a board-heights checkpoint (pretrain-heights)")
    parser.add_argument("--data", required=True, help="collect output of held-out boards")
    parser.add_argument("--states", type=int, default=2000)
    parser.add_argument("--held-out-from", type=int, default=900)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policy = VLMPolicy.load(args.checkpoint)
    tower = policy.model.model.vision_tower
    frames = FrameCache(policy.processor)
    examples = [e for e in load_examples([args.data])
                if e.kind == "propose" and is_held_out(e.task, args.held_out_from)]
    right: dict[str, Counter] = {"true tops": Counter(), "read tops": Counter()}
    states = Counter()
    read_tops: dict[str, dict[str, float]] = {}
    for example in examples[: args.states]:
        label = state_labels(example.root, example.task, example.init_seed, example.t)
        if label is None:
            continue
        verb = parse_action(example.answer).verb
        key = f"{verb} ({pick_up_regime(label)})" if verb == "pick up" else verb
        goal = example.images[0]
        if goal not in read_tops:  # an episode's states share its goal frame
            with torch.no_grad():
                tops, present = tower.piece_tops(*tower.board_masks(frames.pixels([goal]).float()))
            read_tops[goal] = {c: float(tops[0, k]) for k, c in enumerate(COLORS) if present[0, k]}
        read = read_tops[goal]
        states[key] += 1
        for name, guess in (("true tops", label.tops), ("read tops", read)):
            right[name][key] += rule(label, guess) in example.acceptable
    total = sum(states.values())
    print("| expert verb (regime) | states | rule, true tops | rule, tops read off the goal frame |")
    print("|---|---|---|---|")
    for key in sorted(states):
        print(f"| {key} | {states[key]} | {right['true tops'][key] / states[key]:.1%} | "
              f"{right['read tops'][key] / states[key]:.1%} |")
    print(f"| all | {total} | {sum(right['true tops'].values()) / total:.1%} | "
          f"{sum(right['read tops'].values()) / total:.1%} |")


if __name__ == "__main__":
    main()
