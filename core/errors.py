"""Typed errors of the tracker core.

Every bad input is rejected with one of these before it reaches numpy, so callers (the service,
the API) can map them to clear client errors instead of crashing deep inside an array operation.
"""


class TrackerError(Exception):
    """Base class of every error the tracker raises on purpose."""


class InvalidFrameError(TrackerError, ValueError):
    """The frame is empty, not uint8, or not an HxW / HxWx3 array."""


class InvalidBoxError(TrackerError, ValueError):
    """The box is NaN/inf, has zero or negative area, or lies outside the frame."""


class FrameSizeMismatchError(TrackerError, ValueError):
    """The frame size changed in the middle of a sequence."""


class StateFormatError(TrackerError, ValueError):
    """A state blob is malformed, truncated, or of an unknown format version."""


class NotInitializedError(TrackerError, RuntimeError):
    """update() was called before init()."""
