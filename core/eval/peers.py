"""OpenCV trackers (opencv-contrib) as evaluation peers, run the way PEERS.md measured them.

They implement :class:`core.interface.SingleObjectTracker` like our own tracker, so the harness
drives both the same way. OpenCV takes integer boxes, so the 0-based float ground truth is rounded
at initialisation. A failed update (``ok`` false, or an OpenCV exception on a degenerate box) keeps
the last box instead of reporting (0, 0, 0, 0), which the OTB toolkit would otherwise punish as a
miss. Default parameters throughout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

from core.result import Box, TrackResult, TrackState


def _csrt_factory():
    import cv2

    if hasattr(cv2, "TrackerCSRT_create"):
        return cv2.TrackerCSRT_create()
    return cv2.legacy.TrackerCSRT_create()


def _kcf_factory():
    import cv2

    if hasattr(cv2, "TrackerKCF_create"):
        return cv2.TrackerKCF_create()
    return cv2.legacy.TrackerKCF_create()


PEER_FACTORIES: dict[str, Callable[[], object]] = {
    "cv-CSRT": _csrt_factory,
    "cv-KCF": _kcf_factory,
}


def _float_box(box) -> Box:
    x, y, w, h = (float(v) for v in box)
    return x, y, w, h


def integer_box(box) -> tuple[int, int, int, int]:
    """Round a float x, y, w, h to OpenCV's integer rectangle (half up, at least 1 px wide)."""
    x, y, w, h = (float(v) for v in box)
    return (
        int(math.floor(x + 0.5)),
        int(math.floor(y + 0.5)),
        max(1, int(math.floor(w + 0.5))),
        max(1, int(math.floor(h + 0.5))),
    )


class OpenCVPeer:
    """An OpenCV tracker as a :class:`~core.interface.SingleObjectTracker` (0-based boxes).

    OpenCV says only whether an update worked, so the result carries that and nothing more:
    confidence 1 and state ``tracking`` for a good update, confidence 0 and state ``lost`` for a
    failed one (which keeps the last box); PSR 0; scale = the box's size relative to the initial
    box (square root of the area ratio, as our tracker's scale is a factor on both sides).
    ``failures`` counts the failed updates.
    """

    def __init__(self, name: str):
        if name not in PEER_FACTORIES:
            raise ValueError(f"unknown peer {name!r}; known: {', '.join(PEER_FACTORIES)}")
        self.name = name
        self._factory = PEER_FACTORIES[name]
        self._tracker: Any = None
        self._last_box: Box = (0.0, 0.0, 0.0, 0.0)
        self._initial_area = 1.0
        self._age = 0
        self._since_ok = 0
        self.failures = 0

    def init(self, frame: np.ndarray, box: Box) -> TrackResult:
        self._tracker = self._factory()
        self._tracker.init(frame, integer_box(box))
        self._last_box = _float_box(box)
        self._initial_area = max(self._last_box[2] * self._last_box[3], 1e-12)
        self._age = self._since_ok = self.failures = 0
        return self._result(TrackState.INITIALIZED, ok=True)

    def update(self, frame: np.ndarray) -> TrackResult:
        import cv2

        try:
            ok, rect = self._tracker.update(frame)
        except cv2.error:
            ok, rect = False, None
        ok = bool(ok and rect is not None and rect[2] > 0 and rect[3] > 0)
        self._age += 1
        if ok:
            self._last_box = _float_box(rect)
            self._since_ok = 0
        else:
            self.failures += 1
            self._since_ok += 1
        return self._result(TrackState.TRACKING if ok else TrackState.LOST, ok)

    def _result(self, state: TrackState, ok: bool) -> TrackResult:
        _, _, w, h = self._last_box
        return TrackResult(
            box=self._last_box,
            confidence=1.0 if ok else 0.0,
            psr=0.0,
            state=state,
            scale=math.sqrt(w * h / self._initial_area),
            model_updated=ok,
            age=self._age,
            frames_since_confident=self._since_ok,
        )
