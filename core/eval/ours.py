"""Our own trackers (``core.Tracker`` presets) behind the harness's tracker interface.

``core`` is imported lazily: the harness must run the OpenCV peers even while the tracker core
is missing or broken, and say clearly why a ``--preset`` cannot run.
"""

from __future__ import annotations

from collections import Counter
from typing import Any

import numpy as np


class PresetUnavailableError(RuntimeError):
    """A ``--preset`` tracker cannot be built (core not importable, or an unknown preset)."""


def check_preset(preset: str) -> None:
    """Build one config for ``preset`` now, so a bad preset fails before any frame is decoded."""
    _, TrackerConfig = _import_core()
    try:
        TrackerConfig(preset=preset)
    except Exception as exc:  # pydantic's ValidationError or the config's own ValueError
        raise PresetUnavailableError(f"preset {preset!r} rejected by TrackerConfig: {exc}") from exc


def _import_core():
    try:
        from core import Tracker, TrackerConfig
    except Exception as exc:  # ImportError, or any error raised while core initialises
        raise PresetUnavailableError(
            "our tracker presets need `from core import Tracker, TrackerConfig`, which failed: "
            f"{type(exc).__name__}: {exc}. Peers (--peer cv-CSRT --peer cv-KCF) still run."
        ) from exc
    return Tracker, TrackerConfig


class PresetTracker:
    """``core.Tracker(TrackerConfig(preset=...))`` with 0-based float boxes in and out."""

    def __init__(self, preset: str):
        self.name = preset
        self._classes = _import_core()
        self._tracker: Any = None
        self.states: Counter[str] = Counter()

    def init(self, frame: np.ndarray, box) -> tuple[float, float, float, float]:
        Tracker, TrackerConfig = self._classes
        self._tracker = Tracker(TrackerConfig(preset=self.name))
        self.states = Counter()
        result = self._tracker.init(frame, tuple(float(v) for v in box))
        x, y, w, h = (float(v) for v in result.box)
        return x, y, w, h

    def update(self, frame: np.ndarray) -> tuple[float, float, float, float]:
        result = self._tracker.update(frame)
        state = getattr(result, "state", None)
        if state is not None:
            self.states[str(getattr(state, "value", state))] += 1
        x, y, w, h = (float(v) for v in result.box)
        return x, y, w, h

    def stats(self) -> dict:
        return {"states": dict(self.states)}
