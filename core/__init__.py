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
from core.tracker import Tracker, TrackResult

__all__ = [
    "FrameSizeMismatchError",
    "InvalidBoxError",
    "InvalidFrameError",
    "NotInitializedError",
    "StateFormatError",
    "TrackResult",
    "Tracker",
    "TrackerConfig",
    "TrackerError",
]
