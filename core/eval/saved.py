"""Earlier ``run`` outputs, read back for ``compare`` and ``diverge``.

A run folder holds ``report.json`` (per-tracker, per-sequence scores) and one result file per
tracker and sequence, ``<folder>/<tracker>/<sequence>.txt`` (1-based x, y, w, h). A selector is
``DIR`` when the folder holds one tracker, or ``DIR:TRACKER`` to pick one of several.

A run made with ``--perturb N`` records its passes and offsets in report.json's ``perturb``; its
per-sequence scores are the passes' mean, and pass k >= 1 has its own result file,
``<sequence>.pass<k>.txt``. A report without ``perturb`` is one unshifted pass.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from . import otb
from .perturb import format_offsets, result_name


class SavedRunError(ValueError):
    """A selector that does not name one tracker of a run folder; the message says why."""


@dataclass
class SavedRun:
    selector: str  # as given on the command line
    folder: Path
    tracker: str
    report: dict

    @property
    def sequences(self) -> dict[str, dict]:
        """Per-sequence records of report.json: auc, dp (fractions), frames, dataset, ..."""
        return self.report["trackers"][self.tracker]["sequences"]

    @property
    def passes(self) -> int:
        """Passes per sequence (``run --perturb N``; 1 for a plain run)."""
        return int(self.report.get("perturb", {}).get("passes", 1))

    @property
    def offsets(self) -> list[tuple[int, int]]:
        """Each pass's shift of the first box, (x, y) pixels."""
        recorded = self.report.get("perturb", {}).get("offsets", [[0, 0]])
        return [(int(dx), int(dy)) for dx, dy in recorded]

    def result_file(self, sequence: str, pass_index: int = 0) -> Path:
        return self.folder / self.tracker / result_name(sequence, pass_index)

    def boxes(self, sequence: str, pass_index: int = 0) -> np.ndarray:
        """The tracker's (N, 4) 1-based boxes on ``sequence`` in pass ``pass_index``."""
        return otb.read_boxes(self.result_file(sequence, pass_index))

    def manifest_path(self) -> Path | None:
        recorded = self.report.get("manifest")
        return Path(recorded) if recorded and Path(recorded).is_file() else None


def load_saved_run(selector: str) -> SavedRun:
    """``DIR`` or ``DIR:TRACKER`` -> the tracker's saved run (SavedRunError if it is not one)."""
    folder_text, tracker = selector, None
    if not Path(selector).is_dir() and ":" in selector:
        folder_text, _, tracker = selector.rpartition(":")
    folder = Path(folder_text)
    report_path = folder / "report.json"
    if not report_path.is_file():
        raise SavedRunError(f"{selector}: {folder} is not a run folder (no report.json in it)")
    try:
        report = json.loads(report_path.read_text())
        trackers = list(report["trackers"])
    except (ValueError, KeyError, TypeError) as exc:
        raise SavedRunError(f"{selector}: {report_path} is not a harness report ({exc})") from None
    if tracker is None:
        if len(trackers) != 1:
            raise SavedRunError(
                f"{selector}: the folder holds {len(trackers)} trackers ({', '.join(trackers)}); "
                f"pick one as {folder_text}:TRACKER"
            )
        tracker = trackers[0]
    elif tracker not in trackers:
        raise SavedRunError(
            f"{selector}: no tracker {tracker!r} in {report_path} (it has {', '.join(trackers)})"
        )
    return SavedRun(selector=selector, folder=folder, tracker=tracker, report=report)


def check_same_passes(a: SavedRun, b: SavedRun) -> None:
    """SavedRunError unless both runs made the same passes from the same offsets: scores averaged
    over other starts are not paired measurements of the same thing."""
    if a.offsets == b.offsets:
        return

    raise SavedRunError(
        f"cannot pair these runs: {describe_passes(a)}, but {describe_passes(b)}; their per-sequence "
        "scores average different starts. Rerun one of them with the other's --perturb."
    )


def describe_passes(run: SavedRun) -> str:
    """``DIR:T made one pass per sequence`` or ``... made 3 passes per sequence, from ...``."""
    if run.passes == 1:
        return f"{run.selector} made one pass per sequence, from offset {format_offsets(run.offsets)}"
    return f"{run.selector} made {run.passes} passes per sequence, from offsets {format_offsets(run.offsets)}"


def labels(a: SavedRun, b: SavedRun) -> tuple[str, str]:
    """Short names for the two sides: the tracker names, or the selectors when those are equal."""
    if a.tracker != b.tracker:
        return a.tracker, b.tracker
    return a.selector, b.selector


def datasets_of(run: SavedRun, names, manifest: str | Path | None = None) -> dict[str, str | None]:
    """Each sequence's manifest dataset: from ``manifest`` when one is given, else as the report
    recorded it (report version 2 on), else from the manifest the run used."""
    given = otb.load_manifest(manifest) if manifest else {}
    used_path = run.manifest_path()
    used = otb.load_manifest(used_path) if used_path else {}
    out: dict[str, str | None] = {}
    for name in names:
        out[name] = (
            given.get(name, {}).get("dataset")
            or run.sequences.get(name, {}).get("dataset")
            or used.get(name, {}).get("dataset")
        )
    return out
