"""End-to-end tracker tests on a synthetic clip generated here, plus input validation and the
bit-for-bit state round trip."""

import numpy as np
import pytest

from core import (
    FrameSizeMismatchError,
    InvalidBoxError,
    InvalidFrameError,
    NotInitializedError,
    StateFormatError,
    Tracker,
    TrackerConfig,
    TrackerError,
    TrackResult,
)

from helpers.synthetic import H, W, iou, moving_object_clip


@pytest.fixture(scope="module")
def clip():
    return moving_object_clip()


@pytest.mark.parametrize("preset", ["baseline", "sr", "bs", "full"])
def test_tracks_synthetic_object(clip, preset):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset=preset))
    first = tracker.init(frames[0], boxes[0])
    assert first.state == "initialized" and first.box == boxes[0] and first.age == 0
    ious = []
    for frame, truth in zip(frames[1:], boxes[1:]):
        r = tracker.update(frame)
        assert isinstance(r, TrackResult)
        assert 0.0 <= r.confidence <= 1.0 and r.state in ("tracking", "uncertain", "lost")
        ious.append(iou(r.box, truth))
    assert min(ious) > 0.5, f"{preset}: IoU fell to {min(ious):.2f}"
    assert np.mean(ious) > 0.7
    assert r.age == len(frames) - 1 and r.state == "tracking" and r.confidence > 0.3
    assert 0.9 < r.scale < 1.1


def test_grey_clip_and_hw_frames():
    frames, boxes = moving_object_clip(n_frames=15, seed=3, grey=True)
    tracker = Tracker(TrackerConfig(preset="full"))
    tracker.init(frames[0][:, :, 0], boxes[0])  # an HxW frame is accepted
    for frame in frames[1:]:
        r = tracker.update(frame)  # and HxWx3 grey frames afterwards
    assert iou(r.box, boxes[-1]) > 0.5


def test_result_to_dict_is_json_ready(clip):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="baseline"))
    tracker.init(frames[0], boxes[0])
    d = tracker.update(frames[1]).to_dict()
    assert set(d["box"]) == {"x", "y", "w", "h"} and all(type(v) is float for v in d["box"].values())
    assert set(d) >= {
        "box",
        "confidence",
        "psr",
        "state",
        "scale",
        "model_updated",
        "age",
        "frames_since_confident",
    }
    import json

    json.dumps(d)


@pytest.mark.parametrize("preset", ["baseline", "full"])
def test_state_roundtrip_continues_bit_for_bit(clip, preset):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset=preset))
    tracker.init(frames[0], boxes[0])
    for frame in frames[1:6]:
        tracker.update(frame)
    blob = tracker.state_bytes()
    clone = Tracker.from_state(blob)
    assert clone.state_bytes() == blob
    for frame in frames[6:26]:
        a, b = tracker.update(frame), clone.update(frame)
        assert a == b  # identical boxes, confidences, states (==, not approx)
    assert tracker.state_bytes() == clone.state_bytes()


def test_state_size_is_reported_small(clip):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="full"))
    tracker.init(frames[0], boxes[0])
    assert len(tracker.state_bytes()) < 1_000_000


def test_corrupt_state_raises_typed_error(clip):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="baseline"))
    tracker.init(frames[0], boxes[0])
    blob = tracker.state_bytes()
    for bad in (blob[:100], b"\x00" * 16, blob[: len(blob) // 2]):
        with pytest.raises(StateFormatError):
            Tracker.from_state(bad)


def test_reinit_resets_age_and_reports_state(clip):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="baseline"))
    tracker.init(frames[0], boxes[0])
    for frame in frames[1:4]:
        tracker.update(frame)
    r = tracker.reinit(frames[4], boxes[4])
    assert r.state == "reinitialized" and r.age == 0
    assert tracker.update(frames[5]).age == 1


def test_lost_target_goes_uncertain_then_lost_and_stops_learning(clip):
    frames, boxes = clip
    cfg = TrackerConfig(preset="baseline", max_uncertain_frames=3)
    tracker = Tracker(cfg)
    tracker.init(frames[0], boxes[0])
    tracker.update(frames[1])
    blank = np.full_like(frames[0], 128)  # the target vanished: flat frame, no peak
    states = [tracker.update(blank) for _ in range(5)]
    assert [s.state for s in states] == ["uncertain", "uncertain", "uncertain", "lost", "lost"]
    assert not any(s.model_updated for s in states)
    assert states[-1].frames_since_confident == 5


def test_bad_frames_raise_typed_errors(clip):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="baseline"))
    for bad in (
        np.zeros((0, 0, 3), np.uint8),
        frames[0].astype(np.float32),
        np.zeros((4, 4, 4, 3), np.uint8),
        np.zeros((10, 10, 2), np.uint8),
        [[1, 2], [3, 4]],
    ):
        with pytest.raises(InvalidFrameError):
            tracker.init(bad, boxes[0])
    with pytest.raises(NotInitializedError):
        tracker.update(frames[0])
    tracker.init(frames[0], boxes[0])
    with pytest.raises(FrameSizeMismatchError):
        tracker.update(frames[1][:100])
    with pytest.raises(InvalidFrameError):
        tracker.update(frames[1].astype(np.int16))
    assert issubclass(InvalidFrameError, TrackerError)


@pytest.mark.parametrize(
    "box",
    [
        (10, 10, 0, 20),
        (10, 10, 20, -5),
        (float("nan"), 10, 20, 20),
        (10, 10, float("inf"), 20),
        (W + 5, 10, 20, 20),
        (-50, 10, 20, 20),
        (10, H, 20, 20),
        (1, 2, 3),
        "abcd",
        (10, 10, 0.5, 20),
    ],
)
def test_bad_boxes_raise_typed_errors(clip, box):
    frames, _ = clip
    with pytest.raises(InvalidBoxError):
        Tracker(TrackerConfig(preset="baseline")).init(frames[0], box)


def test_box_partly_outside_the_frame_is_accepted(clip):
    frames, _ = clip
    r = Tracker(TrackerConfig(preset="baseline")).init(frames[0], (-10.0, -5.0, 30.0, 30.0))
    assert r.state == "initialized"


@pytest.mark.parametrize(
    "tamper",
    [
        lambda h, a: h["scalars"].update(M=10**6),
        lambda h, a: h["scalars"].update(pos_y="north"),
        lambda h, a: h["scalars"].update(state="asleep"),
        lambda h, a: h["scalars"].pop("scale"),
        lambda h, a: h["config"].update(preset="mystery"),
        lambda h, a: a.pop("model"),
        lambda h, a: a.update(model=a["model"][:, :3]),
    ],
)
def test_tampered_state_raises_typed_error(clip, tamper):
    from core.state import decode, encode

    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="full"))
    tracker.init(frames[0], boxes[0])
    header, arrays = decode(tracker.state_bytes())
    header = {k: v for k, v in header.items() if k not in ("format", "v", "arrays")}
    arrays = dict(arrays)
    tamper(header, arrays)
    with pytest.raises(StateFormatError):
        Tracker.from_state(encode(header, arrays))


@pytest.mark.parametrize(
    "overrides",
    [
        {"scale_filter": True},
        {"detect_with": "g", "attention_every_iter": True},
        {"weight_alternations": 2, "w_mode": "exact", "admm_iterations_early": 3},
        {"update_interval": 2, "fourier_shift_training": False},
        {"fast_fft_grid": False, "newton_iterations": 0},
    ],
)
def test_optional_switches_track_and_roundtrip(clip, overrides):
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="full", **overrides))
    tracker.init(frames[0], boxes[0])
    for frame in frames[1:8]:
        tracker.update(frame)
    clone = Tracker.from_state(tracker.state_bytes())
    for frame in frames[8:20]:
        a, b = tracker.update(frame), clone.update(frame)
        assert a == b
    assert iou(a.box, boxes[19]) > 0.5


def test_recenter_moves_a_stale_checkpoint_to_the_last_box_without_learning(clip):
    """What a `checkpoint` session's failover does: an older state moved to the last box."""
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(preset="full"))
    tracker.init(frames[0], boxes[0])
    for frame in frames[1:4]:
        tracker.update(frame)
    checkpoint = tracker.state_bytes()
    for frame in frames[4:12]:
        last = tracker.update(frame)
    resumed = Tracker.from_state(checkpoint)
    before = Tracker.from_state(checkpoint)
    resumed.recenter(last.box)
    # the position and the size are the last box's (the aspect ratio is the init's, here equal)
    x, y, w, h = last.box
    rx, ry, rw, rh = resumed._box(resumed._scalars)
    assert (rx + rw / 2, ry + rh / 2) == pytest.approx((x + w / 2, y + h / 2), abs=1e-9)
    assert rw * rh == pytest.approx(w * h, rel=1e-9)
    # nothing was learned: every array of the model is the checkpoint's
    assert resumed._arrays.keys() == before._arrays.keys()
    assert all(np.array_equal(resumed._arrays[k], before._arrays[k]) for k in before._arrays)
    # and it tracks on from there, better than the stale checkpoint left where it was
    ious_resumed, ious_stale = [], []
    for frame, truth in zip(frames[12:30], boxes[12:30]):
        ious_resumed.append(iou(resumed.update(frame).box, truth))
        ious_stale.append(iou(before.update(frame).box, truth))
    assert min(ious_resumed) > 0.5 and np.mean(ious_resumed) >= np.mean(ious_stale)
    with pytest.raises(InvalidBoxError):
        resumed.recenter((0, 0, 0, 5))
    with pytest.raises(NotInitializedError):
        Tracker().recenter((1, 1, 5, 5))


def _run_split(clip, config, between=None):
    """Track the clip with locate + finish_update (calling `between(tracker)` in the gap):
    (results, final state bytes)."""
    frames, boxes = clip
    tracker = Tracker(TrackerConfig(**config))
    tracker.init(frames[0], boxes[0])
    results = []
    for frame in frames[1:]:
        results.append(tracker.locate(frame))
        if between is not None:
            between(tracker)
        tracker.finish_update()
    return results, tracker.state_bytes()


@pytest.mark.parametrize("config", [{"preset": "full"}, {"preset": "baseline", "scale_estimator": "dsst"}])
def test_locate_then_finish_update_is_update_exactly(clip, config):
    """The two steps a service answers between give update()'s results and state, byte for
    byte; and the learning really is deferred: the state after `locate` alone is the one
    before, and the first learning frame's state differs from it."""
    frames, boxes = clip
    reference = Tracker(TrackerConfig(**config))
    reference.init(frames[0], boxes[0])
    expected = [reference.update(frame) for frame in frames[1:]]
    results, state = _run_split(clip, config)
    assert results == expected
    assert state == reference.state_bytes()

    tracker = Tracker(TrackerConfig(**config))
    tracker.init(frames[0], boxes[0])
    before = dict(tracker._arrays)
    result = tracker.locate(frames[1])
    assert result.model_updated
    assert all(tracker._arrays[k] is v for k, v in before.items())  # nothing learned yet
    tracker.finish_update()
    assert any(not np.array_equal(tracker._arrays[k], v) for k, v in before.items())
    tracker.finish_update()  # nothing pending: a no-op


def test_a_pending_update_is_finished_before_anything_reads_the_model(clip):
    """state_bytes() and recenter() between the two steps see (and keep) the learned model, and a
    next locate() finishes the last one first: the results stay update()'s."""
    frames, boxes = clip
    reference = Tracker(TrackerConfig(preset="full"))
    reference.init(frames[0], boxes[0])
    expected = [reference.update(frame) for frame in frames[1:]]

    blobs = []
    results, state = _run_split(clip, {"preset": "full"}, between=lambda t: blobs.append(t.state_bytes()))
    assert results == expected and state == reference.state_bytes()
    assert blobs[-1] == state  # the blob taken in the gap already holds the frame's learning

    tracker = Tracker(TrackerConfig(preset="full"))
    tracker.init(frames[0], boxes[0])
    got = [tracker.locate(frame) for frame in frames[1:]]  # never finished explicitly
    assert got == expected and tracker.state_bytes() == reference.state_bytes()

    # recenter after locate learns at the located position, then moves
    a, b = Tracker(TrackerConfig(preset="full")), Tracker(TrackerConfig(preset="full"))
    for t in (a, b):
        t.init(frames[0], boxes[0])
    a.update(frames[1])
    a.recenter(boxes[3])
    b.locate(frames[1])
    b.recenter(boxes[3])
    assert a.state_bytes() == b.state_bytes()
    # a re-init drops what the old target had pending
    b.locate(frames[2])
    b.reinit(frames[2], boxes[2])
    a.reinit(frames[2], boxes[2])
    assert a.state_bytes() == b.state_bytes()
