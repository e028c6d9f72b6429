"""The ``diverge`` command: where does one tracker lose a target that the other keeps?

For each sequence both runs have, and in both directions, the first frame t where the loser's IoU
with the ground truth is below 0.1 while the keeper's is at least 0.1, and the loser's IoU stays
below 0.1 for at least 5 frames from t on (so a one-frame blip is not a loss). Frames whose ground
truth is invalid (NaN, or a value <= 0: no target to overlap) are skipped: they neither start an
event nor count towards, or interrupt, the 5 frames.

Boxes come from the run folders' result files, ground truth and frames from the sequences folder.
``--images DIR`` writes a PNG strip of frames around each event (:mod:`core.eval.strips`). Runs
made with ``run --perturb N`` are compared pass by pass: pass 0 (the unshifted start) by
default, pass k with ``--pass k`` (both runs must have it, from the same offset).
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from . import otb
from .metrics import overlaps, valid_groundtruth
from .perturb import format_offsets
from .saved import SavedRun, SavedRunError, describe_passes, labels, load_saved_run

LOST_IOU = 0.1  # below this IoU the target counts as lost (issue 9)
MIN_LOST_FRAMES = 5  # ... and the loser must stay below it this long
CONTEXT = 2  # valid frames either side of the event shown in the table


def first_divergence(
    loser_iou: np.ndarray,
    keeper_iou: np.ndarray,
    valid: np.ndarray,
    threshold: float = LOST_IOU,
    min_frames: int = MIN_LOST_FRAMES,
) -> int | None:
    """Index of the first frame where the loser has lost the target and the keeper has not (see the
    module docstring), or None. Invalid frames (``valid`` false) are skipped."""
    frames = np.flatnonzero(valid)
    lost = loser_iou[frames] < threshold
    kept = keeper_iou[frames] >= threshold
    for position in np.flatnonzero(lost & kept):
        run = lost[position : position + min_frames]
        if len(run) == min_frames and run.all():
            return int(frames[position])
    return None


@dataclass(frozen=True)
class Divergence:
    sequence: str
    index: int  # 0-based row of the result files
    image: str  # the frame's file name
    lost_by: str
    kept_by: str
    lost_since: int  # 0-based row where the loser's IoU went (and stayed) below LOST_IOU
    window: list[int]  # rows shown around the event (valid frames only)
    iou_lost: list[float]  # the loser's IoU on those rows
    iou_kept: list[float]

    @property
    def frame(self) -> int:
        """1-based frame number within the evaluated sequence (= line of the result file)."""
        return self.index + 1


def lost_since(loser_iou: np.ndarray, valid: np.ndarray, index: int, threshold: float = LOST_IOU) -> int:
    """Start of the loser's run of valid frames below ``threshold`` that holds ``index``. It is
    earlier than the event when both had lost the target and the event is where the other one
    found it again."""
    frames = np.flatnonzero(valid)
    position = int(np.searchsorted(frames, index))
    while position > 0 and loser_iou[frames[position - 1]] < threshold:
        position -= 1
    return int(frames[position])


def _window(valid: np.ndarray, index: int, context: int) -> list[int]:
    frames = np.flatnonzero(valid)
    position = int(np.searchsorted(frames, index))
    return [int(f) for f in frames[max(position - context, 0) : position + context + 1]]


@dataclass
class SequenceDivergences:
    sequence: str
    sequence_data: otb.Sequence
    boxes: dict[str, np.ndarray]  # label -> (N, 4) 1-based boxes
    ious: dict[str, np.ndarray]
    events: list[Divergence]


def find_divergences(
    sequence: otb.Sequence, boxes: dict[str, np.ndarray], context: int = CONTEXT
) -> SequenceDivergences:
    """Both directions' first divergence on one sequence; ``boxes`` maps the two labels to boxes."""
    (name_a, boxes_a), (name_b, boxes_b) = boxes.items()
    ious = {name_a: overlaps(boxes_a, sequence.groundtruth), name_b: overlaps(boxes_b, sequence.groundtruth)}
    valid = valid_groundtruth(sequence.groundtruth)
    events = []
    for loser, keeper in ((name_a, name_b), (name_b, name_a)):
        index = first_divergence(ious[loser], ious[keeper], valid)
        if index is None:
            continue
        window = _window(valid, index, context)
        events.append(
            Divergence(
                sequence=sequence.name,
                index=index,
                image=sequence.frame_paths[index].name,
                lost_by=loser,
                kept_by=keeper,
                lost_since=lost_since(ious[loser], valid, index),
                window=window,
                iou_lost=[float(ious[loser][i]) for i in window],
                iou_kept=[float(ious[keeper][i]) for i in window],
            )
        )
    events.sort(key=lambda e: e.index)
    return SequenceDivergences(sequence.name, sequence, boxes, ious, events)


def _ious(event: Divergence, values: list[float]) -> str:
    return " ".join(
        f"[{v:.2f}]" if row == event.index else f"{v:.2f}" for row, v in zip(event.window, values)
    )


def check_pass(a: SavedRun, b: SavedRun, pass_index: int) -> tuple[int, int]:
    """The offset both runs started pass ``pass_index`` from (SavedRunError if a run lacks that
    pass or the two started it from different offsets)."""
    for run in (a, b):
        if pass_index >= run.passes:
            raise SavedRunError(f"--pass {pass_index}: {describe_passes(run)}")
    offset_a, offset_b = a.offsets[pass_index], b.offsets[pass_index]
    if offset_a != offset_b:
        raise SavedRunError(
            f"--pass {pass_index}: {a.selector} started it from offset {format_offsets([offset_a])}, "
            f"{b.selector} from {format_offsets([offset_b])}"
        )
    return offset_a


def to_markdown(
    a: str,
    b: str,
    results: list[SequenceDivergences],
    skipped: dict[str, str],
    which_pass: str = "",
) -> str:
    """The events as a table; ``which_pass`` names the pass compared (empty for plain runs)."""
    events = [e for r in results for e in r.events]
    lines = [
        f"# Divergences: {a} (A) and {b} (B)" + (f", {which_pass}" if which_pass else ""),
        "",
        f"First frame where one tracker has lost the target (IoU < {LOST_IOU} there and on the next "
        f"{MIN_LOST_FRAMES - 1} valid frames) while the other keeps it (IoU >= {LOST_IOU}). Frame = "
        "line of the result file (1-based); IoUs on the valid frames around it, the event in brackets. "
        "Lost since: where the loser's IoU went below the threshold; when it is earlier than the frame, "
        "both had lost the target and the other one found it again there.",
        "",
        "| sequence | frame | image | lost by | lost since | kept by | IoU of the one that lost "
        "| IoU of the one that kept |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for e in events:
        lines.append(
            f"| {e.sequence} | {e.frame} | {e.image} | {e.lost_by} | {e.lost_since + 1} | {e.kept_by} "
            f"| {_ious(e, e.iou_lost)} | {_ious(e, e.iou_kept)} |"
        )
    if not events:
        lines.append("| (none) | | | | | | | |")
    lost_a = sum(1 for e in events if e.lost_by == a)
    quiet = [r.sequence for r in results if not r.events]
    lines += [
        "",
        f"{len(results)} sequences: {a} loses a target {b} keeps on {lost_a}, {b} loses one {a} "
        f"keeps on {len(events) - lost_a}; no divergence on {len(quiet)}"
        + (f" ({', '.join(quiet)})" if quiet else "")
        + ".",
    ]
    for name, why in skipped.items():
        lines.append(f"Skipped {name}: {why}.")
    lines.append("")
    return "\n".join(lines)


def main(args: argparse.Namespace) -> int:
    from .strips import write_strip

    try:
        run_a, run_b = load_saved_run(args.a), load_saved_run(args.b)
    except SavedRunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    label_a, label_b = labels(run_a, run_b)
    if label_a == label_b:
        print(f"error: A and B are the same run ({args.a})", file=sys.stderr)
        return 2
    pass_index = args.pass_index
    try:
        offset = check_pass(run_a, run_b, pass_index)
    except SavedRunError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sequences_dir = args.sequences or run_a.report.get("sequences_dir")
    if not sequences_dir or not Path(sequences_dir).is_dir():
        print(f"error: sequences folder {sequences_dir!r} not found; give --sequences", file=sys.stderr)
        return 2
    manifest_path = (
        Path(args.manifest) if args.manifest else run_a.manifest_path() or otb.find_manifest(sequences_dir)
    )
    manifest = otb.load_manifest(manifest_path)
    names = [n for n in run_a.sequences if n in run_b.sequences]
    if args.sequence:
        unknown = [n for n in args.sequence if n not in names]
        if unknown:
            print(f"error: not in both runs: {', '.join(unknown)}", file=sys.stderr)
            return 2
        names = [n for n in names if n in args.sequence]

    results, skipped = [], {}
    for name in sorted(names, key=str.lower):
        boxes = {label_a: run_a.boxes(name, pass_index), label_b: run_b.boxes(name, pass_index)}
        rows = len(boxes[label_a])
        if len(boxes[label_b]) != rows:
            skipped[name] = f"{rows} boxes in A's result file, {len(boxes[label_b])} in B's"
            continue
        try:
            sequence = otb.load_sequence(sequences_dir, name, manifest.get(name), max_frames=rows)
        except (OSError, ValueError) as exc:
            skipped[name] = str(exc)
            continue
        if len(sequence) != rows:
            skipped[name] = f"{rows} boxes but {len(sequence)} frames in {sequences_dir}"
            continue
        results.append(find_divergences(sequence, boxes))

    which_pass = ""
    if pass_index or run_a.passes > 1 or run_b.passes > 1:
        which_pass = f"pass {pass_index} (first box shifted by {format_offsets([offset])} px)"
    print(to_markdown(label_a, label_b, results, skipped, which_pass))
    if args.images:
        labels_ab = (label_a, label_b)
        written = [
            write_strip(Path(args.images), r.sequence_data, event, r.boxes, r.ious, labels_ab, pass_index)
            for r in results
            for event in r.events
        ]
        print(f"{len(written)} image strip(s) in {args.images}")
    if args.json:
        events = [
            {
                **asdict(e),
                "frame": e.frame,
                "lost_since_frame": e.lost_since + 1,
                "window_frames": [i + 1 for i in e.window],
            }
            for r in results
            for e in r.events
        ]
        payload = {
            "a": args.a,
            "b": args.b,
            "pass": pass_index,
            "offset": list(offset),
            "lost_iou": LOST_IOU,
            "min_lost_frames": MIN_LOST_FRAMES,
            "sequences": [r.sequence for r in results],
            "skipped": skipped,
            "events": events,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(payload, indent=1) + "\n")
    return 0
