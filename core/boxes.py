"""The one rule for a target box, shared by the tracker and the service.

A box is four finite numbers (x, y, w, h), with w and h of at least one pixel, that overlaps the
frame and is no larger than it. `parse_box` checks the numbers; `check_box` adds the frame.
"""

from __future__ import annotations

import math

from core.errors import InvalidBoxError
from core.result import Box

MIN_SIDE_PX = 1.0  # below one pixel there is nothing to sample a template from


def parse_box(box) -> Box:
    """Four finite numbers with w, h >= MIN_SIDE_PX, from any sequence of four (InvalidBoxError)."""
    try:
        values = [float(v) for v in box]
    except (TypeError, ValueError, OverflowError):
        raise InvalidBoxError(f"box must be four numbers (x, y, w, h), got {box!r:.80}") from None
    if len(values) != 4:
        raise InvalidBoxError(f"box must be four numbers (x, y, w, h), got {len(values)}")
    if not all(math.isfinite(v) for v in values):
        raise InvalidBoxError(f"box has NaN or infinite values: {values}")
    x, y, w, h = values
    if w < MIN_SIDE_PX or h < MIN_SIDE_PX:
        raise InvalidBoxError(f"box must be at least 1x1 pixel, got w={w}, h={h}")
    return x, y, w, h


def check_box(box, frame_hw: tuple[int, int]) -> Box:
    """`parse_box`, and the box must overlap the H x W frame and be no larger than it. (The
    search window is five box sides: a box far larger than the frame cost gigabytes and tens of
    seconds per frame, or failed to allocate.)"""
    x, y, w, h = parse_box(box)
    frame_h, frame_w = frame_hw
    if x >= frame_w or y >= frame_h or x + w <= 0 or y + h <= 0:
        raise InvalidBoxError(f"box {[x, y, w, h]} lies outside the {frame_w}x{frame_h} frame")
    if w > frame_w or h > frame_h:
        raise InvalidBoxError(f"box {w}x{h} is larger than the {frame_w}x{frame_h} frame")
    return x, y, w, h
