"""PNG strips for ``diverge --images``: frames around a divergence with every box drawn.

One panel per frame at offsets :data:`OFFSETS` from the event (those inside the sequence), with
the ground truth and both trackers' boxes in fixed, distinct colours, a tag on each box and the
IoUs above the panel. The event's own panel has a white frame. A title bar names the sequence, the
event and the colours. Every panel shows the same region: the one holding all boxes of the strip,
with a margin (so small targets in aerial video stay visible and motion reads across panels),
scaled to :data:`PANEL_HEIGHT` pixels high.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .diverge import Divergence
    from .otb import Sequence

OFFSETS = (-6, -3, -1, 0, 1, 3, 6)  # frames before/after the event
PANEL_HEIGHT = 240
HEADER = 40  # pixels above each panel for its frame number and IoUs
TITLE = 50  # two lines: the event, then the colour legend
# BGR: green, orange, magenta stay apart for most colour-vision deficiencies and on grey frames
GROUND_TRUTH_COLOUR = (60, 200, 60)
TRACKER_COLOURS = ((0, 150, 255), (255, 60, 230))
_FONT = 0  # cv2.FONT_HERSHEY_SIMPLEX


def _text(image: np.ndarray, text: str, origin: tuple[int, int], colour, scale: float = 0.45) -> None:
    import cv2

    cv2.putText(image, text, origin, _FONT, scale, colour, 1, cv2.LINE_AA)


def _drawable(box: np.ndarray) -> bool:
    return bool(np.all(np.isfinite(box)) and box[2] > 0 and box[3] > 0)


def view_region(boxes: list[np.ndarray], frame_w: int, frame_h: int) -> tuple[int, int, int, int]:
    """0-based x0, y0, x1, y1 (exclusive) holding every 1-based box, plus a margin of the largest
    box side (at least 24 px), widened to an aspect ratio between 1:1 and 2:1 (room for the IoUs above), inside the frame."""
    drawable = [b for b in boxes if _drawable(b)]
    if not drawable:
        return 0, 0, frame_w, frame_h
    left = min(b[0] - 1 for b in drawable)
    top = min(b[1] - 1 for b in drawable)
    right = max(b[0] - 1 + b[2] for b in drawable)
    bottom = max(b[1] - 1 + b[3] for b in drawable)
    margin = max(24.0, max(max(b[2], b[3]) for b in drawable))
    left, top, right, bottom = left - margin, top - margin, right + margin, bottom + margin
    width, height = right - left, bottom - top
    if width < height:
        grow = (height - width) / 2
        left, right = left - grow, right + grow
    elif width > 2.0 * height:
        grow = (width / 2.0 - height) / 2
        top, bottom = top - grow, bottom + grow
    x0, y0 = max(int(np.floor(left)), 0), max(int(np.floor(top)), 0)
    x1, y1 = min(int(np.ceil(right)), frame_w), min(int(np.ceil(bottom)), frame_h)
    return x0, y0, max(x1, x0 + 1), max(y1, y0 + 1)


def _draw_box(
    image: np.ndarray, box: np.ndarray, origin: tuple[int, int], factor: float, colour, tag: str
) -> None:
    """A 1-based x, y, w, h box covers pixels x-1 .. x+w-2 (0-based); drawn relative to the
    region's ``origin`` and scaled by ``factor``."""
    import cv2

    if not _drawable(box):
        return
    x0, y0 = (box[0] - 1 - origin[0]) * factor, (box[1] - 1 - origin[1]) * factor
    x1, y1 = x0 + box[2] * factor, y0 + box[3] * factor
    top_left, bottom_right = (round(x0), round(y0)), (round(x1) - 1, round(y1) - 1)
    cv2.rectangle(image, top_left, bottom_right, colour, 2)
    # each tag has its own corner (GT below the box, A above left, B above right), so the tags
    # stay readable when the boxes coincide
    (width, height), _ = cv2.getTextSize(tag, _FONT, 0.4, 1)
    if tag == "GT":
        tag_x, tag_y = top_left[0], bottom_right[1] + height + 4
    elif tag == "B":
        tag_x, tag_y = bottom_right[0] - width - 2, top_left[1] - 3
    else:
        tag_x, tag_y = top_left[0], top_left[1] - 3
    tag_x = min(max(tag_x, 0), image.shape[1] - width - 2)
    tag_y = min(max(tag_y, height + 2), image.shape[0] - 3)
    cv2.rectangle(image, (tag_x, tag_y - height - 2), (tag_x + width + 2, tag_y + 2), (0, 0, 0), -1)
    _text(image, tag, (tag_x + 1, tag_y), colour, 0.4)


def render_strip(
    sequence: Sequence,
    event: Divergence,
    boxes: dict[str, np.ndarray],
    ious: dict[str, np.ndarray],
    labels: tuple[str, str],
) -> np.ndarray:
    """The strip as a BGR image. ``boxes``/``ious`` are keyed by the two labels (A first)."""
    import cv2

    rows = sorted({event.index + o for o in OFFSETS if 0 <= event.index + o < len(sequence)})
    tags = {labels[0]: "A", labels[1]: "B"}
    colours = dict(zip(labels, TRACKER_COLOURS))
    frames = []
    for row in rows:
        frame = cv2.imread(str(sequence.frame_paths[row]), cv2.IMREAD_COLOR)
        if frame is None:
            raise ValueError(f"cannot decode {sequence.frame_paths[row]}")
        frames.append(frame)
    everything = [sequence.groundtruth[r] for r in rows] + [boxes[label][r] for label in labels for r in rows]
    x0, y0, x1, y1 = view_region(everything, frames[0].shape[1], frames[0].shape[0])
    factor = PANEL_HEIGHT / (y1 - y0)
    size = (max(round((x1 - x0) * factor), 1), PANEL_HEIGHT)
    panels = []
    for row, full_frame in zip(rows, frames):
        frame = cv2.resize(full_frame[y0:y1, x0:x1], size, interpolation=cv2.INTER_AREA)
        _draw_box(frame, sequence.groundtruth[row], (x0, y0), factor, GROUND_TRUTH_COLOUR, "GT")
        for label in labels:
            _draw_box(frame, boxes[label][row], (x0, y0), factor, colours[label], tags[label])
        panel = np.zeros((HEADER + PANEL_HEIGHT, frame.shape[1], 3), np.uint8)
        panel[HEADER:] = frame
        offset = row - event.index
        _text(panel, f"frame {row + 1} ({offset:+d})", (4, 15), (255, 255, 255))
        x = 4
        for label in labels:
            value = ious[label][row]
            text = f"{tags[label]} IoU {value:.2f}" if value >= 0 else f"{tags[label]} IoU -"
            _text(panel, text, (x, 33), colours[label])
            x += 110
        if row == event.index:
            cv2.rectangle(panel, (0, 0), (panel.shape[1] - 1, panel.shape[0] - 1), (255, 255, 255), 2)
        panels.append(panel)
    body = np.hstack(panels)
    title = np.zeros((TITLE, body.shape[1], 3), np.uint8)
    _text(
        title,
        f"{sequence.name}, frame {event.frame}: {event.lost_by} lost the target, {event.kept_by} kept it.",
        (4, 20),
        (255, 255, 255),
        0.5,
    )
    x = 4
    for text, colour in (
        ("GT: ground truth", GROUND_TRUTH_COLOUR),
        (f"A: {labels[0]}", colours[labels[0]]),
        (f"B: {labels[1]}", colours[labels[1]]),
    ):
        _text(title, text, (x, 42), colour, 0.5)
        x += 20 + 9 * len(text)
    return np.vstack([title, body])


def strip_name(event: Divergence, pass_index: int = 0) -> str:
    """``<sequence>_frame<N>_<loser>-lost.png``, with ``_pass<k>`` after the sequence for pass k >= 1."""
    safe = re.sub(r"[^A-Za-z0-9._+-]+", "_", event.lost_by)
    where = event.sequence if pass_index == 0 else f"{event.sequence}_pass{pass_index}"
    return f"{where}_frame{event.frame:05d}_{safe}-lost.png"


def write_strip(
    out_dir: Path,
    sequence: Sequence,
    event: Divergence,
    boxes: dict[str, np.ndarray],
    ious: dict[str, np.ndarray],
    labels: tuple[str, str],
    pass_index: int = 0,
) -> Path:
    import cv2

    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / strip_name(event, pass_index)
    if not cv2.imwrite(str(path), render_strip(sequence, event, boxes, ious, labels)):
        raise OSError(f"cannot write {path}")
    return path
