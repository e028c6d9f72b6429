"""What the tracker reports for a frame: the box, how sure it is, and its state.

`TrackState` is the one list of states that core, the service and the API share. It is a
`StrEnum`, so a state compares equal to its wire name (``TrackState.LOST == "lost"``) and
serialises as that name.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import StrEnum

Box = tuple[float, float, float, float]  # x, y, w, h in pixels, 0-based, top-left corner


class TrackState(StrEnum):
    INITIALIZED = "initialized"  # the frame a target was given on
    REINITIALIZED = "reinitialized"  # the frame a new box was given on (same session)
    TRACKING = "tracking"  # a confident response
    UNCERTAIN = "uncertain"  # low confidence for at most max_uncertain_frames frames
    LOST = "lost"  # low confidence for longer; the box is still the search's best guess, held
    # where it was on frames with no peak at all (the model stays the last confident frame's, and
    # `full` re-detects around the last confident position)

    @property
    def confident(self) -> bool:
        """The states in which the box is the tracker's confident estimate."""
        return self in (TrackState.INITIALIZED, TrackState.REINITIALIZED, TrackState.TRACKING)


@dataclass(frozen=True)
class TrackResult:
    box: Box
    confidence: float
    psr: float
    state: TrackState
    scale: float
    model_updated: bool
    age: int
    frames_since_confident: int

    def to_dict(self) -> dict:
        """JSON-ready fields of the API's result (`box` as {x, y, w, h}, `state` as its name)."""
        out = asdict(self)
        x, y, w, h = self.box
        out["box"] = {"x": float(x), "y": float(y), "w": float(w), "h": float(h)}
        out["state"] = str(self.state)
        return out
