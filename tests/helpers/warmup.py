"""What a warm-up leaves for the first real frames to do, seen from a fresh process.

`first_frames_after(warm_up, presets)` runs, in a new interpreter (nothing compiled or loaded
yet): `warm_up` (Python source), then a tracker init + update on a colour and a grey frame for
each preset. It reports the numba kernels of core.features with their compiled signatures before
and after the warm-up and after those first frames, and the ONNX model files opened by the
warm-up and by the first frames. A complete warm-up leaves the first frames nothing to compile
and no model to open.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

_PROBE = r"""
import json, sys
import numpy as np
import onnxruntime as ort
from numba.core.registry import CPUDispatcher
import core.features.color, core.features.hog, core.features.resize

opened = []
class CountingSession(ort.InferenceSession):  # core.deep opens its models through this name
    def __init__(self, path, *args, **kwargs):
        opened.append(str(path))
        super().__init__(path, *args, **kwargs)
ort.InferenceSession = CountingSession

def kernels():
    return {
        f"{module.__name__}.{name}": len(obj.signatures)
        for module in (core.features.color, core.features.hog, core.features.resize)
        for name, obj in vars(module).items()
        if isinstance(obj, CPUDispatcher)
    }

before = kernels()
exec(sys.argv[1])
warm, opened_by_warm_up = kernels(), list(opened)
del opened[:]

from core import Tracker, TrackerConfig
rng = np.random.default_rng(1)
frames = [rng.integers(0, 256, (240, 320, 3), dtype=np.uint8), rng.integers(0, 256, (240, 320), dtype=np.uint8)]
for preset in json.loads(sys.argv[2]):
    for frame in frames:
        tracker = Tracker(TrackerConfig(preset=preset))
        tracker.init(frame, (100.0, 80.0, 40.3, 52.7))
        tracker.update(frame)
print(json.dumps({"before": before, "warm": warm, "after_first_frames": kernels(),
                  "opened_by_warm_up": opened_by_warm_up, "opened_by_first_frames": opened}))
"""


def first_frames_after(warm_up: str, presets: list[str]) -> dict:
    done = subprocess.run(
        [sys.executable, "-c", _PROBE, warm_up, json.dumps(presets)],
        cwd=REPO,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])
