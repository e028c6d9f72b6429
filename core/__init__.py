"""The tracker core: ASTABSCF (BACF + adaptive spatial weight + background suppression + attention)."""

from core.config import TrackerConfig
from core.errors import (
    FrameSizeMismatchError,
    InvalidBoxError,
    InvalidFrameError,
    NotInitializedError,
    StateFormatError,
    TrackerError,
)
from core.interface import SingleObjectTracker
from core.result import Box, TrackResult, TrackState
from core.tracker import Tracker

__all__ = [
    "Box",
    "FrameSizeMismatchError",
    "InvalidBoxError",
    "InvalidFrameError",
    "NotInitializedError",
    "SingleObjectTracker",
    "StateFormatError",
    "TrackResult",
    "TrackState",
    "Tracker",
    "TrackerConfig",
    "TrackerError",
]
