"""A tracker that fails over the way a `checkpoint` session of the service does, for the harness.

`python -m core.eval run --failover-every N --checkpoint-frames K` wraps each of our trackers in
`CheckpointFailover`: it keeps the state blob of every K-th frame (counted as the service counts,
the init frame being the first), and on every N-th frame throws the live tracker away, restores
the last blob and re-centres it on the box it reported on the frame before
(`Tracker.from_state` + `Tracker.recenter`, the calls the service's worker makes). The resumed
tracker's state becomes the next checkpoint, as the service stores it. Comparing such a run with
a plain one (`compare`) is what a failover every N frames costs in accuracy.
"""

from __future__ import annotations

from core import Tracker
from core.result import Box, TrackResult


class CheckpointFailover:
    def __init__(self, tracker: Tracker, every: int, checkpoint_frames: int):
        if every < 1 or checkpoint_frames < 1:
            raise ValueError("failover every N and checkpoint K frames need N, K >= 1")
        self.tracker = tracker
        self.every = every
        self.checkpoint_frames = checkpoint_frames
        self.failovers = 0
        self._frames = 0  # frames processed, the init frame included
        self._scheduled_at = 0  # the frame count of the last scheduled checkpoint
        self._blob = b""
        self._last_box: Box | None = None

    def init(self, frame, box: Box) -> TrackResult:
        result = self.tracker.init(frame, box)
        self._frames = self._scheduled_at = 1
        self._blob = self.tracker.state_bytes()
        self._last_box = result.box
        return result

    def update(self, frame) -> TrackResult:
        self._frames += 1
        resumed = self._frames % self.every == 0
        if resumed:  # the replica holding the live tracker is gone
            assert self._last_box is not None
            self.tracker = Tracker.from_state(self._blob)
            self.tracker.recenter(self._last_box)
            self.failovers += 1
        result = self.tracker.update(frame)
        self._last_box = result.box
        if self._frames - self._scheduled_at >= self.checkpoint_frames:
            self._scheduled_at = self._frames
            self._blob = self.tracker.state_bytes()
        elif resumed:
            self._blob = self.tracker.state_bytes()
        return result
