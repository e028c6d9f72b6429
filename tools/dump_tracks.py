"""Run tracker presets over sequences and record every frame's full-precision output.

    python tools/dump_tracks.py --sequences path/to/sequences --preset full --out a.npz
    python tools/dump_tracks.py ... --out b.npz --compare a.npz     # exit 1 unless identical

One ``.npz`` holds, per (preset, sequence): the boxes (float64, 0-based), PSR, confidence and the
state of every frame, plus the SHA-256 of the final state blob. ``--compare`` checks another dump
field by field and prints the largest difference; a refactor that must not change results has to
report ``identical`` for every preset and sequence. Accuracy is deterministic with one thread, so
this runs fine on a loaded machine.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
import time
from pathlib import Path

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS"):
    os.environ.setdefault(_name, "1")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core import Tracker, TrackerConfig  # noqa: E402
from core.eval import otb  # noqa: E402

STATE_CODES = {"initialized": 0, "reinitialized": 1, "tracking": 2, "uncertain": 3, "lost": 4}


def run(preset: str, sequence: otb.Sequence, frames) -> dict[str, np.ndarray]:
    tracker = Tracker(TrackerConfig(preset=preset))
    results = [tracker.init(frames[0], sequence.init_box)]
    results += [tracker.update(frame) for frame in frames[1:]]
    digest = hashlib.sha256(tracker.state_bytes()).digest()
    return {
        "box": np.array([r.box for r in results], dtype=np.float64),
        "psr": np.array([r.psr for r in results], dtype=np.float64),
        "confidence": np.array([r.confidence for r in results], dtype=np.float64),
        "state": np.array([STATE_CODES[str(r.state)] for r in results], dtype=np.int8),
        "state_sha256": np.frombuffer(digest, dtype=np.uint8),
    }


def compare(ours: dict, theirs: dict) -> int:
    keys = sorted(k.rsplit("/", 1)[0] for k in ours if k.endswith("/box"))
    different = 0
    for key in keys:
        if f"{key}/box" not in theirs:
            print(f"{key}: missing in the other dump")
            different += 1
            continue
        worst = []
        for field in ("box", "psr", "confidence", "state", "state_sha256"):
            a, b = ours[f"{key}/{field}"], theirs[f"{key}/{field}"]
            if a.shape != b.shape:
                worst.append(f"{field} shape {a.shape} vs {b.shape}")
            elif not np.array_equal(a, b):
                diff = np.abs(a.astype(np.float64) - b.astype(np.float64))
                first = int(np.argmax(diff.reshape(len(diff), -1).max(axis=1) > 0)) if diff.ndim else 0
                worst.append(f"{field} max |diff| {diff.max():.3g} from frame {first}")
        print(f"{key}: {'identical' if not worst else '; '.join(worst)}")
        different += bool(worst)
    print(f"{len(keys) - different} of {len(keys)} identical")
    return 1 if different else 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--sequences", required=True)
    parser.add_argument("--preset", action="append", required=True)
    parser.add_argument("--sequence", action="append", default=[])
    parser.add_argument("--out", required=True)
    parser.add_argument("--compare", default=None, help="another dump to compare with")
    args = parser.parse_args()
    names = args.sequence or otb.list_sequences(args.sequences)
    manifest = otb.load_manifest(otb.find_manifest(args.sequences))
    arrays: dict[str, np.ndarray] = {}
    for name in names:
        sequence = otb.load_sequence(args.sequences, name, manifest.get(name))
        frames = otb.decode_frames(sequence)
        for preset in args.preset:
            started = time.perf_counter()
            for field, value in run(preset, sequence, frames).items():
                arrays[f"{preset}/{name}/{field}"] = value
            print(
                f"{preset:>10} {name:<16} {len(frames):5d} frames {time.perf_counter() - started:6.1f} s",
                flush=True,
            )
    np.savez_compressed(args.out, **arrays)
    if args.compare:
        with np.load(args.compare) as other:
            return compare(arrays, dict(other))
    return 0


if __name__ == "__main__":
    sys.exit(main())
