"""`reflectvlm eval-vlm ... --true-readings top` with only part of what that switch makes
true: the top (a piece's goal top, given for a piece in its place), "top read" (in the
board, in place or stuck), or "exact_where_read": the true top only where the tower
already reads a top (a piece it reads in its place that truly is), so the in-place
decision stays the tower's and only the value is made exact; the rest is read as usual.

    python scripts/probe_true_top.py top eval-vlm --checkpoint models/vlm-default --data data/heldout \
        --states 2000 --threads 2 --true-readings top

docs/vlm.md ("What run 24 gets wrong") has what it measured."""

from __future__ import annotations

import sys

import torch

from orchestrator.cli import main
from services.common.actions import COLORS
from services.vlm_server.vision import CONCEPTS, ColorSlotVisionModel

SPLITS = ("top", "top_read", "exact_where_read")


def only_part_true(split: str) -> None:
    """Patch the tower so that the "top" reading takes only ``split`` from the truth."""
    read = ColorSlotVisionModel.read_concepts
    index = CONCEPTS.index("top" if split == "exact_where_read" else split)

    def read_concepts(self, pixel_values, truth=None, readings=()):
        concepts = read(self, pixel_values, truth, tuple(r for r in readings if r != "top"))
        if "top" in readings:
            k = len(COLORS)
            present = concepts[:, :k, CONCEPTS.index("present")] > 0
            true = truth[:, :k, index].to(concepts) * present
            if split == "exact_where_read":
                both = (concepts[:, :k, index] > 0) & (true > 0)
                true = torch.where(both, true, concepts[:, :k, index])
            concepts[:, :k, index] = true
        return concepts

    ColorSlotVisionModel.read_concepts = read_concepts


if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in SPLITS:
        raise SystemExit(f"usage: probe_true_top.py {{{','.join(SPLITS)}}} eval-vlm ARGS..., got {sys.argv[1:2]}")
    only_part_true(sys.argv[1])
    sys.exit(main(sys.argv[2:]))
