"""Cost of one deep-feature forward (ms), per backbone, input size and onnxruntime thread count.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_deep.py            # all shipped backbones
    .venv/bin/python bench/bench_deep.py --sizes 200 232 --threads 1 2 --repeats 30

Times ``FeatureExtractor.extract`` end to end (normalisation, layout change, forward, NCHW ->
(h, w, C)) on a real frame patch when the shared data set is present (else a random one), after warm-up
runs. Prints a markdown table of median and minimum: on a shared machine the minimum is closer to
the real cost, the median to what a loaded box sees. Sizes are the odd deep grids the tracker uses
(200 px -> 25 cells at stride 8 and 13 at stride 16; 232 -> 29 / 15; 208 -> 26 / 13; 240 -> 30 / 15).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")  # numpy's own work (normalisation) stays single-threaded

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402

from core.deep import SHIPPED, FeatureExtractor, models_dir  # noqa: E402

FRAME = REPO.parent / "shared" / "data" / "sequences" / "Dog1" / "img" / "0001.jpg"


def test_patch(size: int) -> np.ndarray:
    if FRAME.is_file():
        return cv2.resize(cv2.imread(str(FRAME)), (size, size), interpolation=cv2.INTER_AREA)
    return np.random.default_rng(0).integers(0, 256, (size, size, 3), dtype=np.uint8)


def time_extract(extractor: FeatureExtractor, patch: np.ndarray, warmup: int, repeats: int) -> list[float]:
    for _ in range(warmup):
        extractor.extract(patch)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        extractor.extract(patch)
        times.append((time.perf_counter() - start) * 1e3)
    return times


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--backbones", nargs="+", default=sorted(SHIPPED))
    parser.add_argument("--sizes", nargs="+", type=int, default=[200, 208, 232, 240])
    parser.add_argument("--threads", nargs="+", type=int, default=[1, 2])
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--models", type=Path, default=None, help="models directory (default: models/)")
    args = parser.parse_args(argv)

    print(
        f"# bench_deep: onnxruntime {ort.__version__}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} cpus, OMP_NUM_THREADS={os.environ['OMP_NUM_THREADS']}, "
        f"models {models_dir(args.models)}, {args.repeats} runs after {args.warmup} warm-up"
    )
    header = (
        "| backbone | outputs (cells) | input px | "
        + " | ".join(f"{t} thread{'s' if t > 1 else ''} median (min) ms" for t in args.threads)
        + " |"
    )
    print(header)
    print("|" + "---|" * (3 + len(args.threads)))
    for name in args.backbones:
        for size in args.sizes:
            patch = test_patch(size)
            cells = None
            cols = []
            for threads in args.threads:
                extractor = FeatureExtractor(name, threads=threads, models_dir=args.models)
                if cells is None:
                    cells = ", ".join(
                        f"{o.name} {o.channels}ch {o.cells(size)}x{o.cells(size)}"
                        for o in extractor.spec.outputs
                    )
                times = time_extract(extractor, patch, args.warmup, args.repeats)
                cols.append(f"{statistics.median(times):.1f} ({min(times):.1f})")
            print(f"| {name} | {cells} | {size} | " + " | ".join(cols) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
