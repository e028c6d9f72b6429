"""``python -m core.eval``: OTB one-pass evaluation of our presets and the OpenCV peers.

    python -m core.eval --sequences DIR --preset full [--preset baseline ...]
                        [--peer cv-CSRT --peer cv-KCF] --out DIR
                        [--sequence NAME ...] [--max-frames N] [--threads 1] [--manifest FILE]

Writes ``<out>/report.json``, ``<out>/summary.md`` (also printed), ``<out>/plots/*.png`` and the
OTB-style result files ``<out>/<tracker>/<sequence>.txt``.
"""

from __future__ import annotations

import argparse
import os
import sys
from datetime import UTC

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")
_REEXEC_MARK = "CORE_EVAL_THREADS_SET"
_HEAVY_MODULES = ("numpy", "cv2", "numba", "scipy", "onnxruntime")


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m core.eval", description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--sequences", required=True, help="OTB-layout folder: <seq>/img/*.jpg, <seq>/groundtruth_rect.txt"
    )
    parser.add_argument(
        "--preset", action="append", default=[], help="one of our tracker presets (repeatable)"
    )
    parser.add_argument("--peer", action="append", default=[], help="cv-CSRT or cv-KCF (repeatable)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument(
        "--sequence", action="append", default=[], help="evaluate only these sequences (repeatable)"
    )
    parser.add_argument(
        "--max-frames", type=int, default=None, help="truncate every sequence to its first N frames"
    )
    parser.add_argument("--threads", type=int, default=1, help="BLAS/OpenMP/numba/OpenCV threads (default 1)")
    parser.add_argument(
        "--manifest", default=None, help="manifest.json (default: inside or next to --sequences)"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    if not args.preset and not args.peer:
        parser.error("nothing to evaluate: give at least one --preset or --peer")
    if args.threads < 1:
        parser.error("--threads must be at least 1")
    if args.max_frames is not None and args.max_frames < 2:
        parser.error("--max-frames must be at least 2 (one init frame and one update)")
    return args


def pin_threads(threads: int, argv: list[str]) -> None:
    """Fix the thread pools before numpy/OpenCV/numba start them.

    The variables only work if they are set before those libraries load. ``python -m core.eval``
    imports the ``core`` package first, which may already have loaded them; then the process
    re-executes itself once with the variables set, so the pin holds whatever ``core`` imports.
    """
    wanted = str(threads)
    if all(os.environ.get(name) == wanted for name in THREAD_VARIABLES):
        return
    for name in THREAD_VARIABLES:
        os.environ[name] = wanted
    already_loaded = [m for m in _HEAVY_MODULES if m in sys.modules]
    if already_loaded and os.environ.get(_REEXEC_MARK) != wanted:
        os.environ[_REEXEC_MARK] = wanted
        sys.stdout.flush()
        sys.stderr.flush()
        os.execv(sys.executable, [sys.executable, "-m", "core.eval", *argv])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parse_args(argv)
    pin_threads(args.threads, argv)

    from datetime import datetime
    from pathlib import Path

    import cv2

    cv2.setNumThreads(args.threads)

    from . import otb
    from .ours import PresetUnavailableError, check_preset
    from .peers import PEER_FACTORIES
    from .plots import plot_all
    from .report import build_report, summary_markdown, write_report
    from .runner import TrackerSpec, run_all, summarise, write_result_files

    specs: list[TrackerSpec] = []
    for preset in dict.fromkeys(args.preset):
        try:
            check_preset(preset)
        except PresetUnavailableError as exc:
            print(f"error: --preset {preset}: {exc}", file=sys.stderr)
            return 2
        specs.append(TrackerSpec("preset", preset))
    for peer in dict.fromkeys(args.peer):
        if peer not in PEER_FACTORIES:
            print(f"error: unknown --peer {peer!r}; known: {', '.join(PEER_FACTORIES)}", file=sys.stderr)
            return 2
        specs.append(TrackerSpec("peer", peer))
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        print(f"error: tracker names collide: {names}", file=sys.stderr)
        return 2

    try:
        available = otb.list_sequences(args.sequences)
    except FileNotFoundError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    chosen = args.sequence or available
    unknown = [name for name in chosen if name not in available]
    if unknown:
        print(f"error: no such sequence(s) in {args.sequences}: {', '.join(unknown)}", file=sys.stderr)
        return 2
    if not chosen:
        print(f"error: no OTB-layout sequences in {args.sequences}", file=sys.stderr)
        return 2

    manifest_path = Path(args.manifest) if args.manifest else otb.find_manifest(args.sequences)
    manifest = otb.load_manifest(manifest_path)
    sequences = [
        otb.load_sequence(args.sequences, name, manifest.get(name), max_frames=args.max_frames)
        for name in dict.fromkeys(chosen)
    ]
    attributes = {s.name: s.attributes for s in sequences}

    started = datetime.now(UTC)
    load_start = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    total = sum(len(s) for s in sequences) * len(specs)
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        progress = tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True)
    try:
        runs = run_all(specs, sequences, progress)
    except RuntimeError as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        return 1
    finally:
        if progress is not None:
            progress.close()

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summaries = [summarise(runs[s.name], attributes) for s in specs]
    write_result_files(out, runs)
    plot_all(summaries, out / "plots")
    report = build_report(
        summaries,
        runs,
        threads=args.threads,
        command=["python", "-m", "core.eval", *argv],
        sequences_dir=str(args.sequences),
        manifest=str(manifest_path) if manifest_path else None,
        max_frames=args.max_frames,
        started=started,
        load_average_start=load_start,
    )
    write_report(report, out / "report.json")
    markdown = summary_markdown(summaries, runs, report)
    (out / "summary.md").write_text(markdown)
    print(markdown)
    return 0


if __name__ == "__main__":
    sys.exit(main())
