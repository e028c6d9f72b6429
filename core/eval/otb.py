"""OTB-layout datasets: sequence discovery, ground-truth files, manifests and result files.

A sequence folder looks like ``<root>/<name>/img/0001.jpg ...`` plus ``groundtruth_rect.txt``
with one ``x, y, w, h`` row per frame, 1-based (the OTB convention: the top-left pixel of the
image is (1, 1)). Rows may be separated by commas, tabs or spaces, mixed. Some public sets (UAV123,
for one) mark a frame whose target is fully occluded or out of view with a row of NaN (written
``nan``, ``NaN``, any case); such rows are read as NaN and scored as OTB's invalid rows
(:mod:`core.eval.metrics`), except in the first evaluated frame, which the tracker starts from.

Boxes stay 1-based everywhere in this package (ground truth, result files, metrics): both CLE
and IoU are translation invariant, so scoring needs no conversion. Only the tracker interface is
0-based; :func:`to_zero_based` / :func:`to_one_based` convert at that boundary (ALGORITHM.md §5.5).
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")
GROUNDTRUTH_FILE = "groundtruth_rect.txt"
_DELIMITERS = re.compile(r"[,\s]+")


@dataclass
class Sequence:
    """One evaluated sequence: its frames (paths, in order) and the matching 1-based boxes."""

    name: str
    frame_paths: list[Path]
    groundtruth: np.ndarray  # (N, 4) float64, 1-based x, y, w, h; one row per frame_paths entry
    attributes: list[str] = field(default_factory=list)
    colour: str | None = None
    dataset: str | None = None  # the manifest's "dataset" (OTB-2015, UAV123@10fps, ...)

    def __len__(self) -> int:
        return len(self.frame_paths)

    @property
    def init_box(self) -> tuple[float, float, float, float]:
        """The first evaluated frame's ground truth in the tracker's 0-based convention."""
        return tuple(float(v) for v in to_zero_based(self.groundtruth[0]))  # type: ignore[return-value]


def to_zero_based(boxes: np.ndarray) -> np.ndarray:
    """1-based OTB boxes -> 0-based array boxes (x - 1, y - 1; w, h unchanged)."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[..., :2] -= 1.0
    return out


def to_one_based(boxes: np.ndarray) -> np.ndarray:
    """0-based array boxes -> 1-based OTB boxes."""
    out = np.array(boxes, dtype=np.float64, copy=True)
    out[..., :2] += 1.0
    return out


def read_boxes(path: str | Path) -> np.ndarray:
    """Read an (N, 4) box file; commas, tabs and spaces may be mixed, blank lines are skipped.

    Values are returned exactly as written (no convention change): OTB files are 1-based. ``nan``
    in any case (``NaN``, ``NAN``) reads as NaN: that is how some sets mark an absent target.
    """
    rows = []
    for line_number, line in enumerate(Path(path).read_text().splitlines(), start=1):
        text = line.strip()
        if not text:
            continue
        fields = [f for f in _DELIMITERS.split(text) if f]
        if len(fields) != 4:
            raise ValueError(f"{path}:{line_number}: expected 4 numbers x,y,w,h, got {text!r}")
        try:
            rows.append([float(f) for f in fields])
        except ValueError as exc:
            raise ValueError(f"{path}:{line_number}: not a number in {text!r}") from exc
    if not rows:
        raise ValueError(f"{path}: no boxes")
    return np.asarray(rows, dtype=np.float64)


def read_groundtruth(path: str | Path) -> np.ndarray:
    """Read an OTB ``groundtruth_rect.txt``: (N, 4) 1-based x, y, w, h."""
    return read_boxes(path)


def write_results(path: str | Path, boxes_one_based: np.ndarray) -> None:
    """Write an OTB-style result file: one ``x,y,w,h`` line per frame, 1-based."""
    boxes = np.asarray(boxes_one_based, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 4:
        raise ValueError(f"expected (N, 4) boxes, got shape {boxes.shape}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = [",".join(_format_number(v) for v in row) for row in boxes]
    path.write_text("\n".join(lines) + "\n")


def _format_number(value: float) -> str:
    # The shortest text that reads back as the same double (integer boxes, the OpenCV peers',
    # stay short): a file re-scored gives the run's numbers exactly. Rounded to four decimals,
    # a centre error of exactly 1 px read back as 1.0000000012 and failed its threshold.
    if not np.isfinite(value):
        return "nan"
    if value == int(value):
        return str(int(value))
    return repr(float(value))


def load_manifest(path: str | Path | None) -> dict[str, dict]:
    """Manifest entries by sequence name ({} when there is no manifest)."""
    if path is None:
        return {}
    data = json.loads(Path(path).read_text())
    entries = data.get("sequences", []) if isinstance(data, dict) else data
    return {entry["name"]: entry for entry in entries}


def find_manifest(sequences_dir: str | Path) -> Path | None:
    """``manifest.json`` inside the sequences folder or next to it, if either exists."""
    root = Path(sequences_dir)
    for candidate in (root / "manifest.json", root.parent / "manifest.json"):
        if candidate.is_file():
            return candidate
    return None


def list_sequences(sequences_dir: str | Path) -> list[str]:
    """Names of the OTB-layout sequences in a folder (sorted, case-insensitively)."""
    root = Path(sequences_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"sequences folder not found: {root}")
    names = [
        child.name
        for child in root.iterdir()
        if child.is_dir() and (child / "img").is_dir() and (child / GROUNDTRUTH_FILE).is_file()
    ]
    return sorted(names, key=str.lower)


def _evaluated_range(entry: dict) -> tuple[int, int] | None:
    """The 1-based inclusive frame range a manifest asks to evaluate (OTB's David 300-770 etc.).

    ``eval_frame_range`` (or ``frame_range``) counts frames of the image folder in file order.
    ``source_frame_range`` only records where the folder came from, so it is not used here.
    """
    for key in ("eval_frame_range", "frame_range"):
        if entry.get(key) is not None:
            start, end = (int(v) for v in entry[key])
            if start < 1 or end < start:
                raise ValueError(f"{entry.get('name')}: bad {key} {entry[key]}")
            return start, end
    return None


def load_sequence(
    sequences_dir: str | Path,
    name: str,
    manifest_entry: dict | None = None,
    max_frames: int | None = None,
) -> Sequence:
    """Load one sequence's frame list and ground truth.

    With a manifest range [s, e], frames s..e of the image folder are evaluated; the ground truth
    may hold either one row per image (it is cut the same way) or exactly e - s + 1 rows (it
    already starts at frame s, as OTB's David does). ``max_frames`` then keeps the first N.
    """
    folder = Path(sequences_dir) / name
    frame_paths = sorted(p for p in (folder / "img").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    groundtruth = read_groundtruth(folder / GROUNDTRUTH_FILE)
    entry = manifest_entry or {}

    frame_range = _evaluated_range(entry)
    if frame_range is not None:
        start, end = frame_range
        if end > len(frame_paths):
            raise ValueError(f"{name}: range {start}-{end} beyond its {len(frame_paths)} images")
        count = end - start + 1
        if len(groundtruth) == len(frame_paths):
            groundtruth = groundtruth[start - 1 : end]
        elif len(groundtruth) != count:
            raise ValueError(
                f"{name}: {len(groundtruth)} ground-truth rows fit neither the "
                f"{len(frame_paths)} images nor the range {start}-{end}"
            )
        frame_paths = frame_paths[start - 1 : end]
    elif len(groundtruth) != len(frame_paths):
        # Folders with more images than boxes (OTB's David, Tiger1) need an explicit range.
        raise ValueError(
            f"{name}: {len(frame_paths)} images but {len(groundtruth)} ground-truth rows "
            "(give the evaluated range as eval_frame_range in the manifest)"
        )

    if max_frames is not None:
        if max_frames < 1:
            raise ValueError("max_frames must be at least 1")
        frame_paths = frame_paths[:max_frames]
        groundtruth = groundtruth[:max_frames]
    check_first_box(name, groundtruth[0])

    return Sequence(
        name=name,
        frame_paths=list(frame_paths),
        groundtruth=groundtruth,
        attributes=list(entry.get("attributes") or []),
        colour=entry.get("colour"),
        dataset=entry.get("dataset"),
    )


def check_first_box(name: str, row: np.ndarray) -> None:
    """The first evaluated row is where the tracker starts: it must be a real box.

    Later rows may be NaN or empty (an absent target, scored as a failure in success and a success
    in precision), but a one-pass evaluation has nothing to initialise from without this one.
    """
    x, y, w, h = (float(v) for v in row)
    if not all(np.isfinite((x, y, w, h))):
        raise ValueError(
            f"{name}: the first evaluated frame's ground truth is {x}, {y}, {w}, {h} (NaN: target "
            "absent); the tracker cannot start there. Start the evaluated range (eval_frame_range in "
            "the manifest) at a frame where the target is visible."
        )
    if w <= 0 or h <= 0:
        raise ValueError(
            f"{name}: the first evaluated frame's ground truth {x}, {y}, {w}, {h} has no area; "
            "the tracker cannot start there"
        )


def decode_frames(sequence: Sequence) -> list[np.ndarray]:
    """Decode every frame once, as BGR uint8 (grey JPEGs come back as three equal channels)."""
    import cv2  # imported here so metric-only users do not pay for OpenCV

    frames = []
    for path in sequence.frame_paths:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise ValueError(f"cannot decode {path}")
        frames.append(image)
    return frames
