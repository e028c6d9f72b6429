"""The ``speed`` command: issue 9's speed protocol, our trackers against cv-CSRT.

"Update only, one thread, CPU time, interleaved with CSRT on the same frames." Per sequence, every
tracker is initialised on frame 1 (not timed), then each frame is given to every tracker in turn,
the order rotating by one place each frame (with two trackers: A B, B A, A B, ...), so that no
tracker always runs first, after the same neighbour, or later in a load burst. Each ``update`` call
is timed with three clocks:

* ``cpu``: process CPU time (``time.process_time``), the protocol's measure: unlike wall clock it
  hardly moves when other jobs share the cores, and it counts helper threads a library may start;
* ``thread``: CPU time of the calling thread alone; if it is well below ``cpu``, some library ran
  work on other threads, which a one-thread protocol should not allow (a warning is printed);
* ``wall``: ``time.perf_counter``.

A tracker's ratio to CSRT on a sequence is CSRT's total time / its total time over the same
updates (above 1: faster than CSRT). Overall: the median of the per-sequence ratios, and the ratio
of the totals over all frames. Each tracker first makes one untimed 3-frame pass (numba and
OpenCV set-up), as in ``run``. Accuracy is not measured here.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from .evaluate import checked_specs, load_sequences
from .otb import Sequence, decode_frames
from .runner import warm_up
from .specs import PEER, TrackerSpec

REFERENCE = "cv-CSRT"
CLOCKS = ("cpu", "thread", "wall")
HELPER_THREAD_WARNING = 0.9  # thread CPU below 90 % of process CPU: work ran on other threads


@dataclass
class SequenceTiming:
    """Per-update times of every tracker on one sequence, in seconds, per clock."""

    sequence: str
    updates: int
    times: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # tracker -> clock -> (updates,)

    def total(self, tracker: str, clock: str) -> float:
        return float(self.times[tracker][clock].sum())

    def ratio(self, tracker: str, clock: str, reference: str = REFERENCE) -> float:
        return self.total(reference, clock) / self.total(tracker, clock)


def rotation(names: list[str], step: int) -> list[str]:
    """The order of the ``step``-th update: ``names`` rotated by ``step`` places."""
    shift = step % len(names)
    return names[shift:] + names[:shift]


def time_interleaved(
    specs: list[TrackerSpec], sequence: Sequence, frames: list[np.ndarray], on_update=None
) -> SequenceTiming:
    """Initialise fresh trackers on frame 1, then update all of them frame by frame, interleaved."""
    trackers = {spec.name: spec.build() for spec in specs}
    for tracker in trackers.values():
        tracker.init(frames[0], sequence.init_box)
    names = list(trackers)
    updates = len(frames) - 1
    times = {name: {clock: np.empty(updates) for clock in CLOCKS} for name in names}
    for step, frame in enumerate(frames[1:]):
        for name in rotation(names, step):
            tracker = trackers[name]
            cpu, thread, wall = time.process_time(), time.thread_time(), time.perf_counter()
            tracker.update(frame)
            times[name]["wall"][step] = time.perf_counter() - wall
            times[name]["thread"][step] = time.thread_time() - thread
            times[name]["cpu"][step] = time.process_time() - cpu
            if on_update is not None:
                on_update()
    return SequenceTiming(sequence.name, updates, times)


@dataclass
class Overall:
    """One tracker over all sequences."""

    tracker: str
    updates: int
    ms_per_update: dict[str, float]  # clock -> mean
    ratio_median: dict[str, float]  # clock -> median over sequences of the per-sequence ratio
    ratio_all: dict[str, float]  # clock -> total reference time / total time, all frames
    thread_share: float  # thread CPU / process CPU


def overall(tracker: str, timings: list[SequenceTiming]) -> Overall:
    updates = sum(t.updates for t in timings)
    totals = {clock: sum(t.total(tracker, clock) for t in timings) for clock in CLOCKS}
    reference = {clock: sum(t.total(REFERENCE, clock) for t in timings) for clock in CLOCKS}
    return Overall(
        tracker=tracker,
        updates=updates,
        ms_per_update={clock: 1000.0 * totals[clock] / updates for clock in CLOCKS},
        ratio_median={
            clock: float(statistics.median(t.ratio(tracker, clock) for t in timings)) for clock in CLOCKS
        },
        ratio_all={clock: reference[clock] / totals[clock] for clock in CLOCKS},
        thread_share=totals["thread"] / totals["cpu"] if totals["cpu"] > 0 else 1.0,
    )


def to_markdown(command: list[str], timings: list[SequenceTiming], summaries: list[Overall], load) -> str:
    ours = [s.tracker for s in summaries if s.tracker != REFERENCE]
    lines = [
        f"# Speed: update only, interleaved with {REFERENCE} on the same frames",
        "",
        f"Command: `{' '.join(command)}`  ",
        f"{len(timings)} sequences, {summaries[0].updates} updates per tracker; one thread "
        f"(OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}); load average at start "
        f"{'/'.join(f'{v:.2f}' for v in load) if load else 'n/a'}.",
        "",
        f"× {REFERENCE}: how many times faster than {REFERENCE} (its time / the tracker's time over "
        "the same updates); median of the per-sequence ratios / ratio of the totals over all frames.",
        "",
        f"| tracker | CPU ms / update | × {REFERENCE}, CPU time (median / all frames) "
        f"| wall ms / update | × {REFERENCE}, wall clock (median / all frames) |",
        "|---|---|---|---|---|",
    ]
    for s in summaries:
        lines.append(
            f"| {s.tracker} | {s.ms_per_update['cpu']:.2f} | {s.ratio_median['cpu']:.2f}× / "
            f"{s.ratio_all['cpu']:.2f}× | {s.ms_per_update['wall']:.2f} | {s.ratio_median['wall']:.2f}× / "
            f"{s.ratio_all['wall']:.2f}× |"
        )
    for s in summaries:
        if s.thread_share < HELPER_THREAD_WARNING:
            lines += [
                "",
                f"**Warning:** only {s.thread_share:.0%} of {s.tracker}'s CPU time was on the calling "
                "thread: a library ran work on other threads (check the thread pins).",
            ]
    lines += [
        "",
        "## Per sequence (× " + REFERENCE + ", CPU time / wall clock)",
        "",
        "| sequence (updates) | " + " | ".join(ours) + f" | {REFERENCE} CPU ms / update |",
        "|---|" + "---|" * (len(ours) + 1),
    ]
    for t in timings:
        cells = [f"{t.ratio(name, 'cpu'):.2f}× / {t.ratio(name, 'wall'):.2f}×" for name in ours]
        reference_ms = 1000.0 * t.total(REFERENCE, "cpu") / t.updates
        lines.append(f"| {t.sequence} ({t.updates}) | " + " | ".join(cells) + f" | {reference_ms:.2f} |")
    lines.append("")
    return "\n".join(lines)


def to_json(command, timings: list[SequenceTiming], summaries: list[Overall], specs, load) -> dict:
    return {
        "command": command,
        "started_load_average": load,
        "reference": REFERENCE,
        "protocol": "update only, interleaved (order rotates every frame), per-call process CPU time, "
        "thread CPU time and wall clock; ratio = reference time / tracker time",
        "trackers": {spec.name: spec.describe() for spec in specs},
        "overall": {
            s.tracker: {
                "updates": s.updates,
                "ms_per_update": s.ms_per_update,
                "ratio_median": s.ratio_median,
                "ratio_all_frames": s.ratio_all,
                "thread_share": s.thread_share,
            }
            for s in summaries
        },
        "sequences": {
            t.sequence: {
                "updates": t.updates,
                "seconds": {name: {c: t.total(name, c) for c in CLOCKS} for name in t.times},
                "ratio": {name: {c: t.ratio(name, c) for c in CLOCKS} for name in t.times},
            }
            for t in timings
        },
    }


def main(args: argparse.Namespace, argv: list[str]) -> int:
    if REFERENCE not in args.peer:
        print(f"error: the speed protocol times against {REFERENCE}: add --peer {REFERENCE}", file=sys.stderr)
        return 2
    specs = checked_specs(args)
    if specs is None:
        return 2
    try:
        sequences, _ = load_sequences(args)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # ours first, then the peers: the order of the first frame's rotation
    specs = [s for s in specs if s.kind != PEER] + [s for s in specs if s.kind == PEER]
    command = ["python", "-m", "core.eval", *argv]
    load = list(os.getloadavg()) if hasattr(os, "getloadavg") else None

    progress = None
    if not args.no_progress:
        from tqdm import tqdm

        total = sum(len(s) - 1 for s in sequences) * len(specs)
        progress = tqdm(total=total, unit="update", file=sys.stderr, dynamic_ncols=True)
    timings = []
    try:
        for index, sequence in enumerate(sequences):
            if progress is not None:
                progress.set_description(f"{sequence.name}: decoding")
            frames = decode_frames(sequence)
            if index == 0:
                for spec in specs:
                    warm_up(spec, sequence, frames)
            if progress is not None:
                progress.set_description(sequence.name)
            timings.append(
                time_interleaved(specs, sequence, frames, progress.update if progress is not None else None)
            )
    except Exception as exc:  # a tracker bug: say where, as run does
        print(f"\nerror: on {sequence.name}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        if progress is not None:
            progress.close()

    summaries = [overall(spec.name, timings) for spec in specs]
    print(to_markdown(command, timings, summaries, load))
    if args.json:
        payload = to_json(command, timings, summaries, specs, load)
        payload["finished_utc"] = datetime.now(UTC).isoformat()
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(payload, indent=1) + "\n")
    return 0
