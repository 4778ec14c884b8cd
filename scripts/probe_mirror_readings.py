"""`reflectvlm eval-vlm ...` with some of the tower's window readers reading each case
twice, as it is and mirrored left-right, and averaging the two outputs (logits for the
pair and upright readers, voxels for the height reader): test-time mirroring, which the
readers' training (random mirrors, heights.train_reader_epochs) makes a fair second look;
with +shiftN, each of the two moved 1..N pixels left and right too (the readers' max
pooling makes them nearly shift-invariant, so these are more looks at the same piece).

    python scripts/probe_mirror_readings.py heights,relations,upright[+shift1] eval-vlm \
        --checkpoint models/vlm-default --data data/heldout --states 2000 --threads 2
"""

from __future__ import annotations

import sys

from torch import nn

from orchestrator.cli import main
from services.vlm_server import vision

READERS = {"heights": vision.HeightReader, "relations": vision.PairReader, "upright": vision.UprightReader}


def mirror_average(names: list[str], shifts: int = 0) -> None:
    """Patch the readers ``names``: the mean over the case and its mirror image, and with
    ``shifts`` each of those moved 1..shifts pixels left and right too (zeros come in)."""
    def views(x):
        yield from (x, x.flip(-1))
        for d in range(1, shifts + 1):
            for v in (x, x.flip(-1)):
                yield nn.functional.pad(v, (d, 0))[..., :-d]
                yield nn.functional.pad(v, (0, d))[..., d:]

    for name in names:
        cls = READERS[name]
        forward = cls.forward

        def averaged(self, x, forward=forward):
            outs = [forward(self, v) for v in views(x)]
            return sum(outs) / len(outs)

        cls.forward = averaged


if __name__ == "__main__":
    spec = sys.argv[1] if len(sys.argv) > 2 else ""
    names, _, shifts = spec.partition("+shift")
    names = [n for n in names.split(",") if n]
    if not names or any(n not in READERS for n in names) or not (shifts or "0").isdigit():
        raise SystemExit(f"usage: probe_mirror_readings.py READERS[+shiftN] eval-vlm ARGS... (READERS from "
                         f"{sorted(READERS)}), got {spec!r}")
    mirror_average(names, int(shifts or 0))
    sys.exit(main(sys.argv[2:]))
