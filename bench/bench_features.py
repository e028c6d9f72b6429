"""Benchmark of the hand-crafted feature layer (core.features), single thread.

Prints, per feature function on real 200x200 patches cut around the ground-truth target of a
shared sequence: the median and 90th percentile wall-clock milliseconds, the median thread-CPU
milliseconds, and the fastest call (on a loaded shared machine the closest to the uncontended
cost); plus one tracker frame's worth of extraction (5 scales of patch + HOG + CN, windowed,
channel-first), done as core/tracker.py does it ("per window") and with sample_patches +
extract_hc_windowed ("batched", the same arrays).
The "large" rows use a second sequence with a big target (default bag: a 146x132 box whose
5x search window, ~695 pixels, reaches far past its 480x360 frames), window sized as the tracker
sizes it (search_area_scale * sqrt(w * h)), each call on the next frame as in tracking.

    .venv/bin/python bench/bench_features.py [--sequence Couple] [--large-sequence bag]
                                             [--repeats 300] [--cell 4]

Targets (issue 2): fhog <= 0.5 ms, colornames <= 0.3 ms, sample_patch <= 0.2 ms.
"""

from __future__ import annotations

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")  # before numpy / cv2 load their thread pools

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from core.features import (  # noqa: E402
    colornames,
    extract_hc,
    extract_hc_windowed,
    fhog,
    gray_cells,
    intensity_channels,
    is_grey_frame,
    sample_patch,
    sample_patches,
    warmup,
)

DATA_DIR = REPO.parent / "shared" / "data"
PATCH = 200
SEARCH_AREA_SCALE = 5.0  # TrackerConfig's default: the window is 5x the target's side
TARGETS_MS = {"fhog colour": 0.5, "colornames": 0.3, "sample_patch shrink": 0.2, "sample_patch enlarge": 0.2}


def load_patches(sequence: str, n_frames: int):
    """Frames of `sequence` and 0-based target centres from its ground truth."""
    seq_dir = DATA_DIR / "sequences" / sequence
    frames = sorted((seq_dir / "img").glob("*.jpg"))[:n_frames]
    boxes = np.loadtxt(seq_dir / "groundtruth_rect.txt", delimiter=",")[: len(frames)]
    images = [cv2.imread(str(f), cv2.IMREAD_COLOR) for f in frames]
    centres = [(y - 1 + h // 2, x - 1 + w // 2) for x, y, w, h in boxes]  # §1.2, 0-based
    return images, centres


def time_calls(fn, inputs, repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Wall-clock and thread-CPU milliseconds of each call, cycling through the inputs. On a
    shared machine the CPU time leaves out the time the thread waited for a core."""
    wall = np.empty(repeats)
    cpu = np.empty(repeats)
    for i in range(repeats):
        arg = inputs[i % len(inputs)]
        c0 = time.thread_time()
        t0 = time.perf_counter()
        fn(arg)
        wall[i] = (time.perf_counter() - t0) * 1e3
        cpu[i] = (time.thread_time() - c0) * 1e3
    return wall, cpu


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sequence", default="Couple")
    parser.add_argument("--repeats", type=int, default=300)
    parser.add_argument("--large-sequence", default="bag", help="sequence with a big target")
    parser.add_argument("--frames", type=int, default=20, help="frames to cut patches from")
    parser.add_argument("--cell", type=int, default=4)
    parser.add_argument("--json", type=Path, help="also write the numbers here")
    args = parser.parse_args()
    for name in (args.sequence, args.large_sequence):
        if not (DATA_DIR / "sequences" / name).is_dir():
            print(f"shared data not found at {DATA_DIR / 'sequences' / name}", file=sys.stderr)
            return 2
    cv2.setNumThreads(1)
    warmup()

    images, centres = load_patches(args.sequence, args.frames)
    shrink = [(im, c) for im, c in zip(images, centres)]
    colour = [sample_patch(im, c, (240, 240), (PATCH, PATCH)) for im, c in shrink]
    grey = [cv2.cvtColor(p, cv2.COLOR_BGR2GRAY) for p in colour]
    cell = args.cell
    scales = [1.01**k for k in (-2, -1, 0, 1, 2)]

    big_images, big_centres = load_patches(args.large_sequence, args.frames)
    big = list(zip(big_images, big_centres))
    _x, _y, w, h = np.loadtxt(
        DATA_DIR / "sequences" / args.large_sequence / "groundtruth_rect.txt", delimiter=","
    )[0]
    big_side = round(SEARCH_AREA_SCALE * float(np.sqrt(w * h)))
    grid = PATCH // cell
    window = np.outer(np.hanning(grid), np.hanning(grid)).astype(np.float32)
    planes = np.empty((41, grid, grid), np.float32)
    per_frame = np.empty((len(scales), 41, grid, grid), np.float32)

    def windowed_by_hand(p):  # what core/tracker.py does per scale with extract_hc
        np.multiply(extract_hc(p, cell, ("hog", "cn")).transpose(2, 0, 1), window, out=planes)

    def frame_per_window(side):
        """One tracker frame as core/tracker.py extracts it: per scale sample_patch, extract_hc,
        then the channel-first windowing."""

        def run(arg):
            im, c = arg
            for i, s in enumerate(scales):
                patch = sample_patch(im, c, (round(side * s),) * 2, (PATCH, PATCH))
                np.multiply(
                    extract_hc(patch, cell, ("hog", "cn")).transpose(2, 0, 1), window, out=per_frame[i]
                )

        return run

    def frame_batched(side):
        """The same arrays with sample_patches and extract_hc_windowed."""

        def run(arg):
            im, c = arg
            patches = sample_patches(im, c, [(round(side * s),) * 2 for s in scales], (PATCH, PATCH))
            for i, patch in enumerate(patches):
                extract_hc_windowed(patch, cell, ("hog", "cn"), window, per_frame[i])

        return run

    def scales_large_one_call(arg):  # sample_patches: the 5 windows from one read of the frame
        im, c = arg
        sample_patches(im, c, [(round(big_side * s),) * 2 for s in scales], (PATCH, PATCH))

    def scales_large_per_window(arg):
        im, c = arg
        for s in scales:
            sample_patch(im, c, (round(big_side * s),) * 2, (PATCH, PATCH))

    cases = [
        ("sample_patch shrink", lambda a: sample_patch(a[0], a[1], (240, 240), (PATCH, PATCH)), shrink),
        ("sample_patch enlarge", lambda a: sample_patch(a[0], a[1], (160, 160), (PATCH, PATCH)), shrink),
        ("fhog colour", lambda p: fhog(p, cell), colour),
        ("fhog grey", lambda p: fhog(p, cell), grey),
        ("colornames", lambda p: colornames(p, cell), colour),
        ("intensity_channels", lambda p: intensity_channels(p, cell), grey),
        ("gray_cells", lambda p: gray_cells(p, cell), grey),
        ("extract_hc hog+cn", lambda p: extract_hc(p, cell, ("hog", "cn")), colour),
        ("  + transpose * window", windowed_by_hand, colour),
        (
            "extract_hc_windowed hog+cn",
            lambda p: extract_hc_windowed(p, cell, ("hog", "cn"), window, planes),
            colour,
        ),
        ("is_grey_frame", is_grey_frame, images),
        ("frame: 5 scales, per window", frame_per_window(240), shrink),
        ("frame: 5 scales, batched", frame_batched(240), shrink),
        (
            f"sample_patch large {big_side}",
            lambda a: sample_patch(a[0], a[1], (big_side, big_side), (PATCH, PATCH)),
            big,
        ),
        ("5 x sample_patch large", scales_large_per_window, big),
        ("sample_patches large x5", scales_large_one_call, big),
        ("frame large: per window", frame_per_window(big_side), big),
        ("frame large: batched", frame_batched(big_side), big),
    ]
    fh, fw = images[0].shape[:2]
    bh, bw = big_images[0].shape[:2]
    print(
        f"core.features on {args.sequence} ({fw}x{fh} frames, {len(images)} of them), "
        f"{PATCH}x{PATCH} patches, cell {cell}, single thread, {args.repeats} calls each; "
        f"large: {args.large_sequence} ({bw}x{bh} frames, window {big_side})"
    )
    print(
        f"python {platform.python_version()}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    print(f"{'function':28s} {'median ms':>10s} {'p90 ms':>8s} {'cpu median':>11s} {'min ms':>7s}  target")
    results = {}
    for name, fn, inputs in cases:
        wall, cpu = time_calls(fn, inputs, args.repeats)
        med, p90, cpu_med = (float(np.median(wall)), float(np.percentile(wall, 90)), float(np.median(cpu)))
        best = float(wall.min())
        results[name] = {"median_ms": med, "p90_ms": p90, "cpu_median_ms": cpu_med, "min_ms": best}
        target = TARGETS_MS.get(name)
        verdict = "" if target is None else (f"<= {target}" + ("" if med <= target else "  MISSED"))
        print(f"{name:28s} {med:10.3f} {p90:8.3f} {cpu_med:11.3f} {best:7.3f}  {verdict}")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
