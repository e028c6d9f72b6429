"""What a library user gets: `core.Tracker` on the frames exactly as cv2 decodes the JPEGs the
service receives. The service's results must equal these."""

from __future__ import annotations

import cv2
import numpy as np

from core import Tracker, TrackerConfig


def library_results(frames: list[bytes], box, config: dict | None = None, reinit_at=None) -> list[dict]:
    """`TrackResult.to_dict()` per frame: init on frames[0] at `box`, then update; `reinit_at`
    = (index, box) re-inits there instead of updating."""
    tracker = Tracker(TrackerConfig(**(config or {})))
    decoded = [cv2.imdecode(np.frombuffer(f, np.uint8), cv2.IMREAD_COLOR) for f in frames]
    out = [tracker.init(decoded[0], box).to_dict()]
    for i, img in enumerate(decoded[1:], start=1):
        if reinit_at and i == reinit_at[0]:
            out.append(tracker.reinit(img, reinit_at[1]).to_dict())
        else:
            out.append(tracker.update(img).to_dict())
    return out


def library_boxes(frames: list[bytes], box, config: dict | None = None) -> list[dict]:
    """Just the boxes of `library_results` ({x, y, w, h} per frame)."""
    return [r["box"] for r in library_results(frames, box, config)]
