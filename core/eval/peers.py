"""OpenCV trackers (opencv-contrib) as evaluation peers, run the way PEERS.md measured them.

OpenCV takes integer boxes, so the 0-based float ground truth is rounded at initialisation. A
failed update (``ok`` false, or an OpenCV exception on a degenerate box) keeps the last box
instead of reporting (0, 0, 0, 0), which the OTB toolkit would otherwise punish as a miss.
Default parameters throughout.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np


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


def _float_box(box) -> tuple[float, float, float, float]:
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
    """An OpenCV tracker behind the harness's ``init(frame, box) -> box`` / ``update(frame) -> box``.

    Boxes are 0-based x, y, w, h. ``failures`` counts updates that kept the last box.
    """

    def __init__(self, name: str):
        if name not in PEER_FACTORIES:
            raise ValueError(f"unknown peer {name!r}; known: {', '.join(PEER_FACTORIES)}")
        self.name = name
        self._factory = PEER_FACTORIES[name]
        self._tracker: Any = None
        self._last_box: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
        self.failures = 0

    def init(self, frame: np.ndarray, box) -> tuple[float, float, float, float]:
        self._tracker = self._factory()
        self._tracker.init(frame, integer_box(box))
        self._last_box = _float_box(box)
        self.failures = 0
        return self._last_box

    def update(self, frame: np.ndarray) -> tuple[float, float, float, float]:
        import cv2

        try:
            ok, rect = self._tracker.update(frame)
        except cv2.error:
            ok, rect = False, None
        if ok and rect is not None and rect[2] > 0 and rect[3] > 0:
            self._last_box = _float_box(rect)
        else:
            self.failures += 1
        return self._last_box

    def stats(self) -> dict:
        return {"failed_updates": self.failures}
