"""The ``run`` command: one-pass evaluation of every requested tracker on every sequence.

Writes ``<out>/report.json``, ``<out>/summary.md`` (also printed), ``<out>/plots/*.png`` and the
OTB-style result files ``<out>/<tracker>/<sequence>.txt``. With ``--perturb N`` every tracker
tracks every sequence N times from shifted first boxes (:mod:`core.eval.perturb`); the further
passes' results go to ``<out>/<tracker>/<sequence>.pass<k>.txt``.
"""

from __future__ import annotations

import argparse
import os
import sys
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path

from . import otb
from .specs import OURS, SpecError, TrackerSpec, specs_from_args


def load_sequences(args: argparse.Namespace) -> tuple[list[otb.Sequence], Path | None]:
    """The sequences ``--sequences`` / ``--sequence`` / ``--max-frames`` ask for, and the manifest
    used; ValueError / FileNotFoundError with a message on a bad request."""
    available = otb.list_sequences(args.sequences)
    chosen = list(dict.fromkeys(args.sequence or available))
    unknown = [name for name in chosen if name not in available]
    if unknown:
        raise ValueError(f"no such sequence(s) in {args.sequences}: {', '.join(unknown)}")
    if not chosen:
        raise ValueError(f"no OTB-layout sequences in {args.sequences}")
    manifest_path = Path(args.manifest) if args.manifest else otb.find_manifest(args.sequences)
    manifest = otb.load_manifest(manifest_path)
    sequences = [
        otb.load_sequence(args.sequences, name, manifest.get(name), max_frames=args.max_frames)
        for name in chosen
    ]
    return sequences, manifest_path


def checked_specs(args: argparse.Namespace) -> list[TrackerSpec] | None:
    """The trackers to run, or None after printing why they cannot run."""
    try:
        specs = specs_from_args(args.preset, args.variant, args.peer)
    except SpecError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return None
    every = getattr(args, "failover_every", None)
    if every:  # ours fail over as a `checkpoint` session would; the peers run as they are
        failover = (every, args.checkpoint_frames)
        specs = [replace(spec, failover=failover) if spec.kind == OURS else spec for spec in specs]
    return specs


def main(args: argparse.Namespace, argv: list[str]) -> int:
    from .parallel import run_parallel
    from .plots import plot_all
    from .report import build_report, summary_markdown, write_report
    from .runner import run_all, summarise, write_result_files

    specs = checked_specs(args)
    if specs is None:
        return 2
    try:
        sequences, manifest_path = load_sequences(args)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    attributes = {s.name: s.attributes for s in sequences}

    started = datetime.now(UTC)
    load_start = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    total = sum(len(s) for s in sequences) * len(specs) * args.perturb
    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        progress = tqdm(total=total, unit="frame", file=sys.stderr, dynamic_ncols=True)
    try:
        if args.jobs > 1:
            runs = run_parallel(
                specs,
                sequences,
                jobs=args.jobs,
                threads=args.threads,
                sequences_dir=args.sequences,
                manifest=manifest_path,
                max_frames=args.max_frames,
                progress=progress,
                passes=args.perturb,
            )
        else:
            runs = run_all(specs, sequences, progress, passes=args.perturb)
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
        trackers={spec.name: spec.describe() for spec in specs},
        datasets={s.name: s.dataset for s in sequences},
        threads=args.threads,
        jobs=args.jobs,
        command=["python", "-m", "core.eval", *argv],
        sequences_dir=str(args.sequences),
        manifest=str(manifest_path) if manifest_path else None,
        max_frames=args.max_frames,
        started=started,
        load_average_start=load_start,
        passes=args.perturb,
    )
    write_report(report, out / "report.json")
    markdown = summary_markdown(summaries, runs, report)
    (out / "summary.md").write_text(markdown)
    print(markdown)
    return 0
