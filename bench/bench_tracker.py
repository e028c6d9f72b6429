"""Update-only speed (and a quick DP/AUC) of the tracker presets next to OpenCV CSRT, one thread.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_tracker.py [--sequences DIR] [--names a,b]
        [--preset baseline --preset full] [--max-frames N]

Frames are decoded before timing; the clock covers tracker.update() only (init excluded), and the
FPS printed is total updated frames / total update time over the chosen sequences. The score is a
tiny OTB-style scorer (DP at 20 px, 21-threshold success AUC, strict >) for a sanity check; the
evaluation harness (python -m core.eval) is the reference.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from core import Tracker, TrackerConfig
from core.features import warmup

DEFAULT_SEQUENCES = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "sequences"
DEFAULT_NAMES = "Couple,Dog1,Jogging-1,bag,Surfing06"


def load(seq_dir: Path, max_frames: int):
    files = sorted((seq_dir / "img").glob("*.jpg"))[:max_frames]
    truth = np.loadtxt(seq_dir / "groundtruth_rect.txt", delimiter=",")[: len(files)]
    truth[:, :2] -= 1
    return [cv2.imread(str(f)) for f in files], truth


def score(boxes: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    centre = boxes[:, :2] + boxes[:, 2:] / 2
    error = np.linalg.norm(centre - (truth[:, :2] + truth[:, 2:] / 2), axis=1)
    lo = np.maximum(boxes[:, :2], truth[:, :2])
    hi = np.minimum(boxes[:, :2] + boxes[:, 2:], truth[:, :2] + truth[:, 2:])
    inter = np.prod(np.clip(hi - lo, 0, None), axis=1)
    iou = inter / (np.prod(boxes[:, 2:], axis=1) + np.prod(truth[:, 2:], axis=1) - inter)
    valid = np.all(truth > 0, axis=1)
    iou = np.where(valid, iou, -1)
    auc = float(np.mean([(iou > t).mean() for t in np.linspace(0, 1, 21)]))
    return float(np.mean(error <= 20)), auc


class Csrt:
    def __init__(self):
        self.tracker = None
        self.box = None

    def init(self, frame, box):
        params = cv2.TrackerCSRT_Params()
        self.tracker = cv2.TrackerCSRT_create(params)
        self.box = tuple(float(v) for v in box)
        self.tracker.init(frame, tuple(int(round(v)) for v in box))

    def update(self, frame):
        ok, box = self.tracker.update(frame)
        if ok:
            self.box = tuple(float(v) for v in box)
        return self.box


class Ours:
    def __init__(self, preset):
        self.preset = preset

    def init(self, frame, box):
        self.tracker = Tracker(TrackerConfig(preset=self.preset))
        self.tracker.init(frame, tuple(box))

    def update(self, frame):
        return self.tracker.update(frame).box


def run(make, sequences):
    total_time, total_frames, dps, aucs = 0.0, 0, [], []
    for frames, truth in sequences:
        tracker = make()
        tracker.init(frames[0], truth[0])
        boxes = [truth[0]]
        start = time.perf_counter()
        for frame in frames[1:]:
            boxes.append(tracker.update(frame))
        total_time += time.perf_counter() - start
        total_frames += len(frames) - 1
        dp, auc = score(np.array(boxes, dtype=np.float64), truth)
        dps.append(dp)
        aucs.append(auc)
    return total_frames / total_time, 100 * np.mean(dps), 100 * np.mean(aucs)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sequences", type=Path, default=DEFAULT_SEQUENCES)
    parser.add_argument("--names", default=DEFAULT_NAMES)
    parser.add_argument("--preset", action="append")
    parser.add_argument("--max-frames", type=int, default=300)
    parser.add_argument("--no-csrt", action="store_true")
    args = parser.parse_args()
    if not args.sequences.is_dir():
        sys.exit(f"no sequences at {args.sequences}")
    cv2.setNumThreads(1)
    warmup()
    names = args.names.split(",")
    sequences = [load(args.sequences / name, args.max_frames) for name in names]
    frames = sum(len(f) - 1 for f, _ in sequences)
    print(
        f"{len(names)} sequences ({','.join(names)}), {frames} updates, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}"
    )
    rows = []
    if not args.no_csrt:
        rows.append(("cv-CSRT", *run(Csrt, sequences)))
    for preset in args.preset or ["baseline", "sr", "bs", "full"]:
        rows.append((preset, *run(lambda p=preset: Ours(p), sequences)))
    csrt_fps = rows[0][1] if not args.no_csrt else None
    print(f"{'tracker':10s} {'FPS':>7s} {'xCSRT':>6s} {'DP':>6s} {'AUC':>6s}")
    for name, fps, dp, auc in rows:
        ratio = f"{fps / csrt_fps:6.2f}" if csrt_fps else "   -  "
        print(f"{name:10s} {fps:7.1f} {ratio} {dp:6.1f} {auc:6.1f}")


if __name__ == "__main__":
    main()
