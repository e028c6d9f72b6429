"""One-pass evaluation: run every tracker on every sequence, time it, score it.

Each sequence is decoded once and kept in memory; every tracker then sees the same decoded
frames, so the timings cover ``init`` + ``update`` calls only (ALGORITHM.md §5.6: decoding and
drawing excluded, frame 1 included). Trackers run one after another on a sequence, so load from
other work on the machine hits all of them at about the same time.

With ``--perturb N`` (:mod:`core.eval.perturb`) every tracker makes N passes over each sequence,
pass k from the first ground-truth box shifted by ``OFFSETS[k]``; a :class:`SequenceResult` holds
one tracker's passes over one sequence and their averaged scores.
"""

from __future__ import annotations

import statistics
import time
from collections import Counter
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.interface import SingleObjectTracker
from core.result import Box

from .metrics import Scores, average_scores, evaluate_boxes, overlaps
from .otb import Sequence, decode_frames, to_one_based
from .perturb import result_name, shifted
from .specs import TrackerSpec

ALL_SEQUENCES = "ALL"  # the pseudo-attribute under which the overall numbers are stored
LOST_IOU = 0.1  # below this overlap the target is counted as lost (as `diverge` counts it)


@dataclass
class SequenceRun:
    """One pass of one tracker over one sequence: its 1-based boxes, time and scores."""

    tracker: str
    sequence: str
    boxes: np.ndarray  # (N, 4) 1-based x, y, w, h; row 0 is the initial box
    seconds: float  # wall clock spent inside init + update
    scores: Scores
    cpu_seconds: float = 0.0  # process CPU time over the same calls
    stats: dict = field(default_factory=dict)  # {"states": updates per TrackState value}
    pass_index: int = 0  # k: started from the first box shifted by perturb.OFFSETS[k]

    @property
    def frames(self) -> int:
        return len(self.boxes)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else float("inf")

    @property
    def cpu_fps(self) -> float:
        return self.frames / self.cpu_seconds if self.cpu_seconds > 0 else float("inf")


def track_sequence(
    tracker: SingleObjectTracker,
    frames: list[np.ndarray],
    init_box: Box,
    on_frame: Callable[[], None] | None = None,
) -> tuple[np.ndarray, float, float, list[str]]:
    """Run one pass; returns (0-based boxes (N, 4), wall seconds, CPU seconds in the tracker calls,
    the state of every frame: "" for the init frame, then each update's).

    Row 0 is the initial box itself, as the OTB toolkit records it. Only the tracker calls are
    timed; converting boxes and advancing the progress bar are not. Wall clock is the protocol's
    measure (§5.6); process CPU time is kept beside it because, unlike wall clock, it does not
    grow when other processes take the shared cores away (with one thread the two agree on an
    idle machine).
    """
    boxes = np.empty((len(frames), 4), dtype=np.float64)
    states = [""]
    wall, cpu = time.perf_counter, time.process_time
    wall_start, cpu_start = wall(), cpu()
    tracker.init(frames[0], init_box)
    seconds, cpu_seconds = wall() - wall_start, cpu() - cpu_start
    boxes[0] = init_box
    if on_frame:
        on_frame()
    for index in range(1, len(frames)):
        wall_start, cpu_start = wall(), cpu()
        result = tracker.update(frames[index])
        seconds += wall() - wall_start
        cpu_seconds += cpu() - cpu_start
        boxes[index] = result.box
        states.append(result.state.value)
        if on_frame:
            on_frame()
    return boxes, seconds, cpu_seconds, states


def run_on_sequence(
    spec: TrackerSpec, sequence: Sequence, frames: list[np.ndarray], on_frame=None, pass_index: int = 0
) -> SequenceRun:
    """One pass of a fresh tracker, started from the first box shifted by pass ``pass_index``'s
    offset and scored against the true ground truth (row 0 is the shifted start box)."""
    start = shifted(sequence.init_box, pass_index)
    boxes0, seconds, cpu_seconds, states = track_sequence(spec.build(), frames, start, on_frame)
    boxes = to_one_based(boxes0)
    ious = overlaps(boxes, sequence.groundtruth)
    return SequenceRun(
        tracker=spec.name,
        sequence=sequence.name,
        boxes=boxes,
        seconds=seconds,
        cpu_seconds=cpu_seconds,
        scores=evaluate_boxes(boxes, sequence.groundtruth),
        stats={"states": dict(Counter(states[1:])), "state_vs_iou": state_vs_iou(states, ious)},
        pass_index=pass_index,
    )


def state_vs_iou(states: list[str], ious: np.ndarray) -> dict[str, list[int]]:
    """Per reported state, how many updates had the target (IoU >= LOST_IOU with a valid ground
    truth) and how many had not: what `lost` or `tracking` meant on this sequence."""
    table: dict[str, list[int]] = {}
    for state, iou in zip(states[1:], ious[1:]):
        if iou < 0:  # no valid ground truth on this frame
            continue
        counts = table.setdefault(state, [0, 0])
        counts[0 if iou >= LOST_IOU else 1] += 1
    return table


WARM_UP_FRAMES = 3


def warm_up(spec: TrackerSpec, sequence: Sequence, frames: list[np.ndarray]) -> None:
    """One short untimed pass, so one-off process costs (numba compiling or loading its cache,
    OpenCV's lazy set-up) are not charged to whichever sequence happens to run first: a service
    worker pays them once at start, not per frame. A fresh tracker is built for the timed runs.
    """
    tracker = spec.build()
    tracker.init(frames[0], sequence.init_box)
    for frame in frames[1:WARM_UP_FRAMES]:
        tracker.update(frame)


def run_sequence(
    specs: list[TrackerSpec],
    sequence: Sequence,
    frames: list[np.ndarray],
    warmed: set[str],
    on_frame: Callable[[], None] | None = None,
    on_tracker: Callable[[TrackerSpec, int], None] | None = None,
    passes: int = 1,
) -> list[SequenceRun]:
    """Every tracker, one after another, on one decoded sequence, ``passes`` times: pass 0 of
    every tracker, then pass 1 of every tracker, and so on (so load from other work on the
    machine still hits all trackers alike).

    ``warmed`` holds the trackers this process has already warmed up (see :func:`warm_up`); it is
    updated here. A crash is a tracker bug, not a tracking failure: it stops the run with a
    RuntimeError that says which tracker crashed on which sequence.
    """
    runs = []
    for pass_index in range(passes):
        for spec in specs:
            if on_tracker is not None:
                on_tracker(spec, pass_index)
            try:
                if spec.name not in warmed:
                    warm_up(spec, sequence, frames)
                    warmed.add(spec.name)
                runs.append(run_on_sequence(spec, sequence, frames, on_frame, pass_index))
            except Exception as exc:
                where = sequence.name if passes == 1 else f"{sequence.name} (pass {pass_index})"
                raise RuntimeError(f"{spec.name} crashed on {where}: {type(exc).__name__}: {exc}") from exc
    return runs


@dataclass
class SequenceResult:
    """One tracker on one sequence over all its passes (one, without ``--perturb``).

    ``scores`` averages the passes' curves, so its AUC is the mean of the passes' AUCs; time and
    the state counts add up over the passes, and FPS is every pass's frames over all their time.
    """

    passes: list[SequenceRun]  # in pass order: passes[k].pass_index == k
    scores: Scores = field(init=False)
    stats: dict = field(init=False)

    def __post_init__(self) -> None:
        if [run.pass_index for run in self.passes] != list(range(len(self.passes))):
            raise ValueError("a sequence's passes must be 0, 1, ... in order")
        self.scores = Scores(
            precision=np.mean([run.scores.precision for run in self.passes], axis=0),
            success=np.mean([run.scores.success for run in self.passes], axis=0),
        )
        self.stats = merge_stats([run.stats for run in self.passes])

    @property
    def tracker(self) -> str:
        return self.passes[0].tracker

    @property
    def sequence(self) -> str:
        return self.passes[0].sequence

    @property
    def frames(self) -> int:
        """The sequence's length (every pass tracks all of it)."""
        return self.passes[0].frames

    @property
    def tracked_frames(self) -> int:
        return sum(run.frames for run in self.passes)

    @property
    def seconds(self) -> float:
        return sum(run.seconds for run in self.passes)

    @property
    def cpu_seconds(self) -> float:
        return sum(run.cpu_seconds for run in self.passes)

    @property
    def fps(self) -> float:
        return self.tracked_frames / self.seconds if self.seconds > 0 else float("inf")

    @property
    def cpu_fps(self) -> float:
        return self.tracked_frames / self.cpu_seconds if self.cpu_seconds > 0 else float("inf")

    @property
    def auc_spread(self) -> float:
        """max − min AUC over the passes (0 for one pass): how much the start decided."""
        aucs = [run.scores.auc for run in self.passes]
        return max(aucs) - min(aucs)


def merge_stats(per_pass: list[dict]) -> dict:
    """The passes' state counts added up (one pass: its own counts)."""
    states: Counter[str] = Counter()
    table: dict[str, list[int]] = {}
    for stats in per_pass:
        states.update(stats.get("states", {}))
        for state, (kept, missed) in stats.get("state_vs_iou", {}).items():
            counts = table.setdefault(state, [0, 0])
            counts[0] += kept
            counts[1] += missed
    return {"states": dict(states), "state_vs_iou": table}


def group_passes(
    specs: list[TrackerSpec], sequences: Iterable[Sequence], runs: Iterable[SequenceRun]
) -> dict[str, list[SequenceResult]]:
    """Per tracker (in ``specs`` order), one :class:`SequenceResult` per sequence (in
    ``sequences`` order) from every pass in ``runs``, in whatever order those came."""
    by_key: dict[tuple[str, str], list[SequenceRun]] = {}
    for run in runs:
        by_key.setdefault((run.tracker, run.sequence), []).append(run)
    names = [sequence.name for sequence in sequences]
    return {
        spec.name: [
            SequenceResult(sorted(by_key[(spec.name, name)], key=lambda run: run.pass_index))
            for name in names
        ]
        for spec in specs
    }


def run_all(
    specs: list[TrackerSpec],
    sequences: list[Sequence],
    progress=None,
    passes: int = 1,
) -> dict[str, list[SequenceResult]]:
    """Every tracker on every sequence, ``passes`` times each, in this process; ``progress`` is a
    tqdm-like bar advanced once per frame of every pass. :func:`core.eval.parallel.run_parallel`
    is the same over workers."""
    runs: list[SequenceRun] = []
    on_frame = (lambda: progress.update(1)) if progress is not None else None
    warmed: set[str] = set()
    for sequence in sequences:
        if progress is not None:
            progress.set_description(f"{sequence.name}: decoding")
        frames = decode_frames(sequence)

        def describe(spec: TrackerSpec, pass_index: int, name: str = sequence.name) -> None:
            if progress is not None:
                suffix = f" / pass {pass_index}" if passes > 1 else ""
                progress.set_description(f"{name} / {spec.name}{suffix}")

        runs += run_sequence(specs, sequence, frames, warmed, on_frame, describe, passes)
        del frames
    return group_passes(specs, sequences, runs)


@dataclass
class TrackerSummary:
    """Overall and per-attribute scores plus speed of one tracker over all its sequences."""

    name: str
    groups: dict[str, Scores]  # ALL_SEQUENCES and each attribute -> averaged curves
    group_fps: dict[str, tuple[float, float]]  # group -> median per-sequence (wall, CPU-time) FPS
    fps_median: float  # median over sequences of per-sequence FPS
    fps_total: float  # all frames / all seconds
    cpu_fps_median: float  # the same two over process CPU time
    cpu_fps_total: float
    frames: int
    seconds: float


def summarise(runs: list[SequenceResult], attributes: dict[str, list[str]]) -> TrackerSummary:
    """Average a tracker's per-sequence curves overall and per attribute (each sequence weighs
    the same, whatever its number of passes); FPS over every pass."""
    if not runs:
        raise ValueError("no runs to summarise")
    members_of = {ALL_SEQUENCES: runs}
    for attribute in sorted({a for r in runs for a in attributes.get(r.sequence, [])}):
        members_of[attribute] = [r for r in runs if attribute in attributes.get(r.sequence, [])]
    groups = {g: average_scores([r.scores for r in members]) for g, members in members_of.items()}
    group_fps = {
        g: (
            float(statistics.median(r.fps for r in members)),
            float(statistics.median(r.cpu_fps for r in members)),
        )
        for g, members in members_of.items()
    }
    frames = sum(r.tracked_frames for r in runs)
    seconds = sum(r.seconds for r in runs)
    cpu_seconds = sum(r.cpu_seconds for r in runs)
    return TrackerSummary(
        name=runs[0].tracker,
        groups=groups,
        group_fps=group_fps,
        fps_median=float(statistics.median(r.fps for r in runs)),
        fps_total=frames / seconds if seconds > 0 else float("inf"),
        cpu_fps_median=float(statistics.median(r.cpu_fps for r in runs)),
        cpu_fps_total=frames / cpu_seconds if cpu_seconds > 0 else float("inf"),
        frames=frames,
        seconds=seconds,
    )


def write_result_files(out_dir: str | Path, runs: dict[str, list[SequenceResult]]) -> None:
    """OTB-style ``<out>/<tracker>/<sequence>.txt`` files (pass 0), 1-based x, y, w, h, and
    ``<sequence>.pass<k>.txt`` for every further pass."""
    from .otb import write_results

    for tracker, results in runs.items():
        for result in results:
            for run in result.passes:
                write_results(Path(out_dir) / tracker / result_name(run.sequence, run.pass_index), run.boxes)
