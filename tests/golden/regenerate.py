"""Regenerate the golden outputs: every preset on the two clips in tests/golden/sequences.

    .venv/bin/python tests/golden/regenerate.py          # rewrites tests/golden/expected.json

Only run this on purpose, after a change that is meant to change results (and whose effect was
measured on the dev set). The diff of expected.json then shows which presets and clips moved; the
commit that changes results carries the new file. tests/test_golden.py compares against it.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parents[1]))

import cv2  # noqa: E402
import numpy as np  # noqa: E402

from core import Tracker, TrackerConfig  # noqa: E402
from core.config import PRESETS  # noqa: E402

SEQUENCES = HERE / "sequences"
EXPECTED = HERE / "expected.json"
CLIPS = ("Crossing", "Girl")


def clip(name: str) -> tuple[list[np.ndarray], tuple[float, float, float, float]]:
    """The clip's frames (BGR, as cv2 decodes them) and its 0-based first box."""
    folder = SEQUENCES / name
    frames = [cv2.imread(str(p), cv2.IMREAD_COLOR) for p in sorted((folder / "img").glob("*.jpg"))]
    first = (folder / "groundtruth_rect.txt").read_text().splitlines()[0]
    x, y, w, h = (float(v) for v in first.replace("\t", ",").split(","))
    return frames, (x - 1.0, y - 1.0, w, h)


def track(preset: str, name: str) -> dict[str, list]:
    frames, box = clip(name)
    tracker = Tracker(TrackerConfig(preset=preset))
    results = [tracker.init(frames[0], box)] + [tracker.update(f) for f in frames[1:]]
    return {
        "box": [list(r.box) for r in results],
        "psr": [r.psr for r in results],
        "state": [str(r.state) for r in results],
    }


def presets() -> list[str]:
    """Every preset; the deep ones only where their models are built (`make models`)."""
    from core.deep import ModelFileError

    names = []
    for preset in PRESETS:
        try:
            Tracker(TrackerConfig(preset=preset))
        except ModelFileError:
            print(f"skipping {preset}: its models are not built (make models)", file=sys.stderr)
            continue
        names.append(preset)
    return names


def main() -> int:
    expected = {preset: {name: track(preset, name) for name in CLIPS} for preset in presets()}
    EXPECTED.write_text(json.dumps(expected, indent=None, separators=(",", ":")) + "\n")
    print(f"wrote {EXPECTED} ({', '.join(expected)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
