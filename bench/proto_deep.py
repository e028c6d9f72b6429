"""Deep-block sweep: DP/AUC and process-CPU FPS of one TrackerConfig over the development
sequences (the measurement behind docs/BENCHMARKS.md "Deep features"; the harness
``python -m core.eval`` is the reference for the final table).

    OMP_NUM_THREADS=1 .venv/bin/python bench/proto_deep.py --preset full-deep \
        [--set deep_weight=0.6 --set deep_backbone=resnet50_1by2_layer2 ...] [--names a,b]

FPS = all frames (init included) / process CPU time of init + update, frames decoded beforehand.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np
from bench_tracker import DEFAULT_SEQUENCES, load, score

from core import Tracker, TrackerConfig


def parse_value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="full-deep")
    ap.add_argument("--set", action="append", default=[], help="field=value (JSON value or a bare string)")
    ap.add_argument("--names", default="")
    ap.add_argument("--max-frames", type=int, default=100000)
    args = ap.parse_args()
    overrides = dict(item.split("=", 1) for item in args.set)
    overrides = {k: parse_value(v) for k, v in overrides.items()}
    config = TrackerConfig(preset=args.preset, **overrides)
    names = args.names.split(",") if args.names else sorted(p.name for p in DEFAULT_SEQUENCES.iterdir())
    dps, aucs, per, cpu, frames, size = [], [], [], 0.0, 0, 0
    for name in names:
        images, truth = load(DEFAULT_SEQUENCES / name, args.max_frames)
        tracker = Tracker(config)
        boxes = [truth[0]]
        c0 = time.process_time()
        tracker.init(images[0], tuple(truth[0]))
        for image in images[1:]:
            boxes.append(tracker.update(image).box)
        cpu += time.process_time() - c0
        frames += len(images)
        size = max(size, len(tracker.state_bytes()))
        dp, auc = score(np.array(boxes, dtype=float), truth)
        dps.append(dp), aucs.append(auc), per.append(f"{100 * auc:.0f}")
    print(
        f"{args.preset} {overrides} DP {100 * np.mean(dps):.1f} AUC {100 * np.mean(aucs):.1f} "
        f"cpuFPS {frames / cpu:.1f} max_state {size / 1e6:.2f} MB per {' '.join(per)}"
    )


if __name__ == "__main__":
    main()
