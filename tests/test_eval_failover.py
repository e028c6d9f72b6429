"""`core.eval run --failover-every N`: our tracker failing over as a `checkpoint` session does."""

from __future__ import annotations

import pytest

from core import Tracker, TrackerConfig
from core.eval.failover import CheckpointFailover
from core.eval.specs import OURS, TrackerSpec

from helpers.synthetic import moving_object_clip


@pytest.fixture(scope="module")
def clip():
    return moving_object_clip()


def test_without_a_failover_it_is_the_tracker_itself(clip):
    frames, boxes = clip
    plain = Tracker(TrackerConfig(preset="baseline"))
    wrapped = CheckpointFailover(Tracker(TrackerConfig(preset="baseline")), every=10_000, checkpoint_frames=5)
    assert plain.init(frames[0], boxes[0]) == wrapped.init(frames[0], boxes[0])
    for frame in frames[1:]:
        assert plain.update(frame) == wrapped.update(frame)
    assert wrapped.failovers == 0


def test_a_failover_restores_the_last_checkpoint_re_centred_on_the_last_box(clip):
    frames, boxes = clip
    k, every = 4, 10
    wrapped = CheckpointFailover(Tracker(TrackerConfig(preset="baseline")), every=every, checkpoint_frames=k)
    reference = Tracker(TrackerConfig(preset="baseline"))
    wrapped.init(frames[0], boxes[0])
    reference.init(frames[0], boxes[0])
    checkpoint, last = reference.state_bytes(), None
    for i, frame in enumerate(frames[1 : every - 1], start=2):  # frames processed 2 .. every-1
        last = reference.update(frame)
        assert wrapped.update(frame) == last
        if i in (1 + k, 1 + 2 * k):  # the service's schedule: K frames after the init frame
            checkpoint = reference.state_bytes()
    resumed = Tracker.from_state(checkpoint)
    resumed.recenter(last.box)
    assert wrapped.update(frames[every - 1]) == resumed.update(frames[every - 1])
    assert wrapped.failovers == 1


def test_the_spec_carries_the_failover_through_json():
    spec = TrackerSpec(OURS, "full", {"preset": "full"}, failover=(100, 30))
    again = TrackerSpec.from_json(spec.to_json())
    assert again == spec and isinstance(again.build(), CheckpointFailover)
    assert TrackerSpec.from_json(TrackerSpec(OURS, "b", {"preset": "baseline"}).to_json()).failover is None
