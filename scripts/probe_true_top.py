"""`reflectvlm eval-vlm ... --true-readings top` with only one of the two columns that
switch makes true: the top (a piece's goal top, given for a piece in its place) or
"top read" (in the board, in place or stuck); the rest is read as usual.

    python scripts/probe_true_top.py top eval-vlm --checkpoint models/vlm-default --data data/heldout \
        --states 2000 --threads 2 --true-readings top

docs/vlm.md ("What run 24 gets wrong") has what it measured."""

from __future__ import annotations

import sys

from orchestrator.cli import main
from services.common.actions import COLORS
from services.vlm_server.vision import CONCEPTS, ColorSlotVisionModel

SPLITS = ("top", "top_read")


def only_one_true(column: str) -> None:
    """Patch the tower so that the "top" reading takes ``column`` alone from the truth."""
    index, read = CONCEPTS.index(column), ColorSlotVisionModel.read_concepts

    def read_concepts(self, pixel_values, truth=None, readings=()):
        concepts = read(self, pixel_values, truth, tuple(r for r in readings if r != "top"))
        if "top" in readings:
            k = len(COLORS)
            present = concepts[:, :k, CONCEPTS.index("present")] > 0
            concepts[:, :k, index] = truth[:, :k, index].to(concepts) * present
        return concepts

    ColorSlotVisionModel.read_concepts = read_concepts


if __name__ == "__main__":
    if len(sys.argv) < 3 or sys.argv[1] not in SPLITS:
        raise SystemExit(f"usage: probe_true_top.py {{{','.join(SPLITS)}}} eval-vlm ARGS..., got {sys.argv[1:2]}")
    only_one_true(sys.argv[1])
    sys.exit(main(sys.argv[2:]))
