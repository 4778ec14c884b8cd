"""Training speed over a frozen vision tower (``train-vlm --tower-lr 0``): the same
run twice, once reading every frame through the tower at every step (as before the
tower was frozen) and once reading each frame once (``ColorSlotVisionModel.freeze``:
its tokens cached), seconds per step in the first epoch (every frame new) and after
it (every frame seen), and the ratio, measured in one run.

    .venv/bin/python bench/train_vlm.py --data data/expert [--checkpoint models/vlm-default]
                                        [--examples 320] [--epochs 3] [--threads 2]

``--data`` is a ``reflectvlm collect`` output (propose and reflect examples). Prints a
JSON object and a table. Both runs train the same examples in the same order from the
same weights; their losses are printed side by side (they agree to float rounding).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from services.common.training_log import read_metrics  # noqa: E402
from services.vlm_server.train import TrainConfig, train  # noqa: E402
from services.vlm_server.vision import ColorSlotVisionModel  # noqa: E402


def timed_run(config: TrainConfig, cached: bool) -> dict:
    freeze = ColorSlotVisionModel.freeze
    if not cached:  # the weights held, the frames read afresh: what --tower-lr 0 did before
        ColorSlotVisionModel.freeze = lambda self: self.requires_grad_(False)
    try:
        record = train(config, progress=False)
    finally:
        ColorSlotVisionModel.freeze = freeze
    rows = [r for r in read_metrics(Path(config.out) / "metrics.jsonl") if "loss" in r]
    per_epoch = len(rows) // config.epochs
    first, rest = rows[per_epoch - 1]["elapsed_s"], rows[-1]["elapsed_s"] - rows[per_epoch - 1]["elapsed_s"]
    return {"steps": len(rows), "first_epoch_s_per_step": round(first / per_epoch, 3),
            "later_epochs_s_per_step": round(rest / (len(rows) - per_epoch), 3),
            "train_seconds": record["train_seconds"], "final_loss": record["final_loss"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, help="a reflectvlm collect output directory")
    parser.add_argument("--checkpoint", default="models/vlm-default", help="a board-concepts checkpoint to train")
    parser.add_argument("--examples", type=int, default=320, help="training examples drawn from --data")
    parser.add_argument("--epochs", type=int, default=3, help="epochs over them (>= 2: the later ones are cached)")
    parser.add_argument("--batch-size", type=int, default=16)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    if args.epochs < 2:
        parser.error(f"--epochs must be >= 2 (the first reads every frame, the rest are what the cache saves), "
                     f"got {args.epochs}")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, cached in (("read every step", False), ("read once", True)):
            config = TrainConfig(data=[args.data], out=str(Path(tmp) / name.replace(" ", "-")), init=args.checkpoint,
                                 epochs=args.epochs, batch_size=args.batch_size, lr=2e-4, tower_lr=0.0,
                                 readout_weight=1.0, kinds=["propose", "reflect"], max_examples=args.examples,
                                 threads=args.threads, eval_examples=0, seed=0)
            results[name] = timed_run(config, cached)
    before, after = results["read every step"], results["read once"]
    summary = {"examples": args.examples, "epochs": args.epochs, "batch_size": args.batch_size,
               "threads": args.threads, "runs": results,
               "speedup_first_epoch": round(before["first_epoch_s_per_step"] / after["first_epoch_s_per_step"], 2),
               "speedup_later_epochs": round(before["later_epochs_s_per_step"] / after["later_epochs_s_per_step"], 2),
               "speedup_whole_run": round(before["train_seconds"] / after["train_seconds"], 2)}
    print(json.dumps(summary, indent=2))
    print("\n| run | steps | s/step, epoch 1 | s/step, later | whole run s | final loss |")
    print("|---|---|---|---|---|---|")
    for name, r in results.items():
        print(f"| {name} | {r['steps']} | {r['first_epoch_s_per_step']} | {r['later_epochs_s_per_step']} | "
              f"{r['train_seconds']} | {r['final_loss']:.5f} |")
    print(f"\nspeed-up: epoch 1 {summary['speedup_first_epoch']}x, later epochs {summary['speedup_later_epochs']}x, "
          f"whole run {summary['speedup_whole_run']}x")


if __name__ == "__main__":
    main()
