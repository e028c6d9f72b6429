"""Robustness switches of the tracker: learning gated by response quality, no learning while the
target is not tracked, re-detection around the last confident position, and the diagnostics that
show what the tracker decided. Each test also runs the switch off, so a switch that silently
became a no-op fails here."""

from __future__ import annotations

import numpy as np
import pytest

from core import Tracker, TrackerConfig

from helpers.synthetic import Scene, iou

# The full preset with every robustness rule off (the paper's ASTABSCF): the tests switch the rules
# on one by one from here, so they do not depend on which rules the preset itself carries.
PAPER = {
    "preset": "full",
    "quality_rate": 0.1,
    "quality_ref_min": 0.0,
    "learn_min_quality": 0.0,
    "track_min_quality": 0.0,
    "learn_only_tracking": False,
    "redetect": False,
}
GATED = {
    "learn_min_quality": 0.6,
    "track_min_quality": 0.6,
    "learn_only_tracking": True,
    "quality_ref_min": 0.75,
}


def _occlusion_clip():
    """The object drifts right; frames 12-17 a grey occluder covers it; then it is visible again."""
    scene = Scene(seed=1)
    frames, boxes = [], []
    for t in range(30):
        center = (80 + 2.0 * t, 90.0)
        occluder = (int(center[0]) - 45, 40, 90, 100) if 12 <= t < 18 else None
        frame, box = scene.frame(center, occluder)
        frames.append(frame)
        boxes.append(box)
    return frames, boxes


def _run(config: dict, frames, first_box, diagnostics=False):
    tracker = Tracker(TrackerConfig(**config))
    tracker.record_diagnostics = diagnostics
    results = [tracker.init(frames[0], first_box)]
    seen = [None]
    for frame in frames[1:]:
        results.append(tracker.update(frame))
        seen.append(tracker.diagnostics)
    return results, seen


def test_gated_learning_skips_the_occluded_frames_and_keeps_the_target():
    frames, boxes = _occlusion_clip()
    gated, diagnostics = _run({**PAPER, **GATED}, frames, boxes[0], diagnostics=True)
    occluded = range(13, 18)
    assert not any(gated[i].model_updated for i in occluded), "the gate let the occluder into the model"
    assert any(gated[i].state != "tracking" for i in occluded)
    assert all(diagnostics[i]["quality"] < 0.6 for i in occluded if not gated[i].model_updated)
    assert iou(gated[-1].box, boxes[-1]) > 0.5
    assert gated[-1].state == "tracking" and gated[-1].model_updated

    ungated, _ = _run(PAPER, frames, boxes[0])
    assert any(ungated[i].model_updated for i in occluded), "without the gate the model learns the occluder"


def test_no_learning_outside_state_tracking():
    frames, boxes = _occlusion_clip()
    config = {**PAPER, "track_min_quality": 0.6}  # occluded frames are not 'tracking'
    free, _ = _run(config, frames, boxes[0])
    assert any(r.model_updated and r.state != "tracking" for r in free[1:]), (
        "the clip must have frames that learn while not tracking, or this test proves nothing"
    )
    strict, _ = _run({**config, "learn_only_tracking": True}, frames, boxes[0])
    assert all(r.state == "tracking" for r in strict[1:] if r.model_updated)


def _jump_clip():
    """The object sits still, vanishes for 3 frames and comes back far away: about 1.2 search
    windows off, beyond what one window can see."""
    scene = Scene(size=(360, 480), obj=(30, 26), seed=2)
    frames, boxes = [], []
    for t in range(40):
        if t < 10:
            center = (150.0, 120.0)
        elif t < 13:
            center = None
        else:
            center = (150.0 + 105.0, 120.0 + 70.0)
        frame, box = scene.frame(center)
        frames.append(frame)
        boxes.append(box)
    return frames, boxes


def test_redetection_finds_a_target_that_reappears_far_away():
    frames, boxes = _jump_clip()
    config = {**PAPER, **GATED, "redetect_min_quality": 0.8}
    searched, diagnostics = _run({**config, "redetect": True}, frames, boxes[0], diagnostics=True)
    assert any(d and d["redetected"] for d in diagnostics), "re-detection never moved the target"
    assert iou(searched[-1].box, boxes[-1]) > 0.5 and searched[-1].state == "tracking"
    stuck, _ = _run(config, frames, boxes[0])
    assert iou(stuck[-1].box, boxes[-1]) < 0.1, "without re-detection the target is out of reach"


def test_a_candidate_located_later_is_the_candidate_located_at_once():
    """Re-detection locates the peak (Newton, PSR) only of the coarse candidates it refines; done
    later, that gives exactly the values a detection that locates at once has."""
    frames, boxes = _jump_clip()
    tracker = Tracker(TrackerConfig(**{**PAPER, **GATED, "redetect": True}))
    tracker.init(frames[0], boxes[0])
    for frame in frames[1:6]:
        tracker.update(frame)
    s = tracker._require_scalars("test")
    ones = np.ones(1)
    for center in [(s.pos_y, s.pos_x), (s.pos_y + 30.0, s.pos_x - 25.0)]:
        at_once = tracker._detect(s, frames[6], center, ones, with_deep=False)
        unlocated = tracker._detect(s, frames[6], center, ones, with_deep=False, locate=False)
        assert unlocated.response_hat is not None and unlocated.psr == 0.0
        later = tracker._located(unlocated)
        assert (later.dy, later.dx, later.psr) == (at_once.dy, at_once.dx, at_once.psr)
        assert later.response_hat is None and at_once.psr > 0
        np.testing.assert_array_equal(later.response, at_once.response)


def test_a_vanished_target_is_reported_lost_and_no_candidate_is_accepted():
    scene = Scene(seed=3)
    frames, boxes = [], []
    for t in range(25):
        frame, box = scene.frame((100.0, 90.0) if t < 5 else None)
        frames.append(frame)
        boxes.append(box)
    results, diagnostics = _run(
        {**PAPER, **GATED, "redetect": True, "redetect_min_quality": 0.8, "max_uncertain_frames": 5},
        frames,
        boxes[0],
        True,
    )
    assert [r.state for r in results[-5:]] == ["lost"] * 5
    assert not any(d["redetected"] for d in diagnostics[5:]), "a jump onto background"
    assert not any(r.model_updated for r in results[6:])


def test_diagnostics_are_recorded_only_when_asked():
    frames, boxes = _occlusion_clip()
    tracker = Tracker(TrackerConfig(preset="full"))
    tracker.init(frames[0], boxes[0])
    tracker.update(frames[1])
    assert tracker.diagnostics is None
    tracker.record_diagnostics = True
    result = tracker.update(frames[2])
    d = tracker.diagnostics
    assert d is not None and d["psr"] == pytest.approx(result.psr) and d["state"] == result.state
    assert d["learned"] == result.model_updated and d["response"].ndim == 2
    grid = tracker.hc.grid
    assert d["response"].shape == (grid.M, grid.N)
    assert d["hc_weight"].shape == (grid.crop_h, grid.crop_w)
    assert d["hc_mask"].shape == (grid.crop_h, grid.crop_w)
    assert np.all((d["hc_attention_share"] >= 0) & (d["hc_attention_share"] <= 1))


@pytest.mark.parametrize("preset", ["baseline", "full"])
def test_frames_with_nothing_to_respond_to_do_not_shrink_the_box(preset):
    """On a black frame every scale's peak is 0. The tie went to the smallest scale, and the
    box shrank by 2 % a frame to below a pixel and stayed there when the scene came back."""
    frame, box = Scene(seed=3).frame((120.0, 90.0))
    tracker = Tracker(TrackerConfig(preset=preset))
    tracker.init(frame, box)
    black = np.zeros_like(frame)
    for _ in range(60):
        result = tracker.update(black)
    assert result.box[2:] == pytest.approx(box[2:], rel=1e-6)


@pytest.mark.parametrize("box", [(0.0, 0.0, 500.0, 50.0), (-9000.0, -9000.0, 10000.0, 10000.0)])
def test_a_box_larger_than_the_frame_is_refused(box):
    """Its search window (five box sides) cost gigabytes and tens of seconds, or failed to
    allocate, before the first frame was tracked."""
    from core.errors import InvalidBoxError

    frame = np.zeros((240, 320, 3), np.uint8)
    with pytest.raises(InvalidBoxError, match="larger than the 320x240 frame"):
        Tracker(TrackerConfig(preset="baseline")).init(frame, box)
    Tracker(TrackerConfig(preset="baseline")).init(
        frame, (0.0, 0.0, 320.0, 240.0)
    )  # the frame itself is a box


@pytest.mark.parametrize("preset", ["baseline", "full", "deep", "full-deep"])
def test_a_flat_response_leaves_the_box_where_it_was(preset):
    """A constant frame gives no peak (PSR below the confidence floor): the box stays put. Before,
    it slid with the flat response's noise, the deep presets by about 45 px a frame, off the
    frame at confidence 0."""
    from core.deep import BUILD_COMMAND, available

    config = TrackerConfig(preset=preset)
    if config.deep_backbone is not None and config.deep_backbone not in available():
        pytest.skip(f"deep model {config.deep_backbone} not built; run `{BUILD_COMMAND}`")
    frame, box = Scene(seed=5).frame((120.0, 90.0))
    tracker = Tracker(config)
    tracker.init(frame, box)
    grey = np.full_like(frame, 128)
    for _ in range(20):
        result = tracker.update(grey)
        assert result.confidence == 0.0
    assert result.box == pytest.approx(box, abs=1e-6)
