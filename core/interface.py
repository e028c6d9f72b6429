"""The interface every single-object tracker of the project is driven through.

`core.Tracker` implements it; so do the OpenCV peers of the evaluation harness
(`core.eval.peers`) and whatever the command line runs in-process. The harness and the CLI's
local mode are written against this protocol only, so a result is always a typed `TrackResult`.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from core.result import Box, TrackResult


@runtime_checkable
class SingleObjectTracker(Protocol):
    def init(self, frame: np.ndarray, box: Box) -> TrackResult:
        """Start on `frame` (HxWx3 BGR or HxW uint8) with the target at `box` (0-based x, y, w, h)."""
        ...

    def update(self, frame: np.ndarray) -> TrackResult:
        """Track the target into the next frame."""
        ...
