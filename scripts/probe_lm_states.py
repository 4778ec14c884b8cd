"""Does the language model compute what the answer needs? (issue 17 exploration)

Linear read-outs of a checkpoint's language-model hidden states, layer by layer, on
held-out propose states: at each colour word of the prompt's colour list and at that
colour's slot token of the current frame, is the piece a candidate to pick up
(expert status READY or BAD_D), in the board (at_goal), held. Fitted on the states of
the first half of the held-out boards, scored on the second half (neither trained
on), so a high score means the information is linearly there at that layer; "majority"
is what a read-out that sees nothing scores.

    python scripts/probe_lm_states.py --checkpoint results/vlm/boardpairs-run6 --data data/heldout --states 2000
"""

from __future__ import annotations

import argparse
import random

import torch

from services.vlm_server.model import VLMPolicy
from services.vlm_server.perception import _fit_linear, color_list_positions, state_labels
from services.vlm_server.train import FrameCache, collate, load_examples
from services.vlm_server.vision import CLASS_NAMES

TARGETS = ("candidate", "at_goal", "held")


def targets(label, color: str) -> list[float]:
    return [float(label.status.get(color) in ("READY", "BAD_D")), float(label.facts[color]["at_goal"]),
            float(label.facts[color]["held"])]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--data", required=True, help="collect output of held-out boards (900-999)")
    parser.add_argument("--states", type=int, default=2000)
    parser.add_argument("--split", type=int, default=950, help="boards below fit the read-outs, the rest score them")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    policy = VLMPolicy.load(args.checkpoint)
    model, tok = policy.model, policy.tokenizer
    frames = FrameCache(policy.processor)
    image_id = model.config.image_token_id
    examples = [e for e in load_examples([args.data]) if e.kind == "propose"]
    examples = random.Random(0).sample(examples, min(args.states, len(examples)))
    rows = {"word": [], "slot": []}
    ys, fits = [], []
    with torch.inference_mode():
        for e in examples:
            label = state_labels(e.root, e.task, e.init_seed, e.t)
            if label is None or not label.status:
                continue
            inputs = collate(policy.processor, [e], frames)
            ids = inputs["input_ids"][0]
            out = model(input_ids=inputs["input_ids"], attention_mask=inputs["attention_mask"],
                        pixel_values=inputs["pixel_values"], output_hidden_states=True)
            hidden = torch.stack(out.hidden_states)[:, 0]  # [layers + 1, T, D]
            words = color_list_positions(ids.tolist(), tok)
            images = (ids == image_id).nonzero().flatten()
            per_image = len(images) // len(e.images)
            current = images[per_image:2 * per_image]
            for color in label.colors:
                if color not in words:
                    continue
                rows["word"].append(hidden[:, words[color]])
                rows["slot"].append(hidden[:, current[CLASS_NAMES.index(color)]])
                ys.append(targets(label, color))
                fits.append(e.task < args.split)
    y = torch.tensor(ys)
    fit = torch.tensor(fits)
    print(f"{len(ys)} (state, colour) cases, {int(fit.sum())} fit / {int((~fit).sum())} scored")
    majority = ((y[~fit] == (y[fit].mean(0) > 0.5).float()).float().mean(0) * 100).tolist()
    print("majority: " + ", ".join(f"{t} {m:.1f} %" for t, m in zip(TARGETS, majority, strict=True)))
    for where, stack in rows.items():
        x = torch.stack(stack).float()  # [N, layers + 1, D]
        for layer in range(x.shape[1]):
            head = _fit_linear(x[fit, layer], y[fit])
            with torch.no_grad():
                predicted = (head(x[~fit, layer]) > 0).float()
            acc = ((predicted == y[~fit]).float().mean(0) * 100).tolist()
            cand = y[~fit, 0] == 1
            recall = float(predicted[cand, 0].mean() * 100)
            print(f"{where:5s} layer {layer}: " + ", ".join(f"{t} {a:.1f} %" for t, a in zip(TARGETS, acc, strict=True))
                  + f" (candidates found: {recall:.1f} %)")


if __name__ == "__main__":
    main()
