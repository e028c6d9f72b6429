"""``python -m core.eval diverge``: the first frame where one tracker loses what the other keeps."""

from __future__ import annotations

import json

import cv2
import numpy as np
from eval_support import (
    HARNESS_SEQUENCES,
    SEQUENCES,
    harness_run,
    moving_square_sequence,
    needs_shared_data,
    run_cli,
)

from core.eval import otb
from core.eval.diverge import find_divergences, first_divergence
from core.eval.metrics import overlaps
from core.eval.strips import (
    GROUND_TRUTH_COLOUR,
    HEADER,
    PANEL_HEIGHT,
    TITLE,
    TRACKER_COLOURS,
    render_strip,
    view_region,
)


def _ious(*values: float) -> np.ndarray:
    return np.asarray(values, dtype=np.float64)


def test_a_loss_must_last_five_frames():
    keeper = np.full(12, 0.8)
    blip = _ious(0.7, 0.6, 0.05, 0.0, 0.0, 0.0, 0.5, 0.6, 0.7, 0.7, 0.7, 0.7)  # 4 frames below 0.1
    valid = np.ones(12, bool)
    assert first_divergence(blip, keeper, valid) is None
    lost = _ious(0.7, 0.6, 0.05, 0.0, 0.0, 0.0, 0.5, 0.6, 0.09, 0.0, 0.0, 0.0)
    assert first_divergence(lost, keeper, valid) is None  # the second loss has only 4 frames left
    lost[7] = 0.0
    assert first_divergence(lost, keeper, valid) == 7
    assert first_divergence(lost, keeper, valid, min_frames=4) == 2


def test_the_other_tracker_must_keep_the_target_on_that_frame():
    loser = _ious(0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    keeper = _ious(0.5, 0.05, 0.09, 0.1, 0.3, 0.3, 0.3, 0.3)  # 0.1 counts as kept (>=)
    assert first_divergence(loser, keeper, np.ones(8, bool)) == 3
    assert first_divergence(loser, loser, np.ones(8, bool)) is None  # both lost: no divergence


def test_invalid_frames_are_skipped():
    # The target is absent (invalid ground truth, IoU -1) on rows 3-4: they neither end the loss
    # nor count towards its five frames, and an absent target never starts one.
    loser = _ious(0.6, 0.0, 0.0, -1, -1, 0.0, 0.0, 0.0, 0.5)
    keeper = _ious(0.6, 0.5, 0.5, -1, -1, 0.5, 0.5, 0.5, 0.5)
    valid = loser >= 0
    assert first_divergence(loser, keeper, valid) == 1
    assert first_divergence(loser[:8], keeper[:8], valid[:8], min_frames=6) is None


def _stub_boxes(groundtruth: np.ndarray, lose_from: int) -> np.ndarray:
    boxes = groundtruth.copy()
    boxes[lose_from:, 0] += 60  # far from the target: IoU 0
    return boxes


def test_find_divergences_in_both_directions(tmp_path):
    groundtruth = moving_square_sequence(tmp_path, "Square", frames=20)
    sequence = otb.load_sequence(tmp_path, "Square")
    boxes = {"one": _stub_boxes(groundtruth, 12), "two": _stub_boxes(groundtruth, 4)}
    boxes["one"][:4] = groundtruth[:4]
    result = find_divergences(sequence, boxes)
    assert [(e.lost_by, e.kept_by, e.frame, e.image) for e in result.events] == [
        ("two", "one", 5, "0005.jpg")
    ]
    event = result.events[0]
    assert event.window == [2, 3, 4, 5, 6] and event.iou_lost[2] == 0.0 and event.iou_kept[2] == 1.0
    # From frame 13 both have lost it, so "one" never loses a target "two" keeps.
    boxes["two"][12:] = groundtruth[12:]
    events = find_divergences(sequence, boxes).events
    assert [(e.lost_by, e.frame, e.lost_since) for e in events] == [("two", 5, 4), ("one", 13, 12)]
    # Both lose it at frame 5; "two" finds it again at frame 9: the event is there, lost since 5.
    boxes = {"one": _stub_boxes(groundtruth, 4), "two": _stub_boxes(groundtruth, 4)}
    boxes["two"][8:] = groundtruth[8:]
    events = find_divergences(sequence, boxes).events
    assert [(e.lost_by, e.frame, e.lost_since + 1) for e in events] == [("one", 9, 5)]


def test_view_region_holds_every_box_with_a_margin():
    boxes = [np.array([101.0, 51.0, 20.0, 10.0]), np.array([141.0, 61.0, 20.0, 10.0]), np.array([np.nan] * 4)]
    x0, y0, x1, y1 = view_region(boxes, 640, 360)
    assert (x0, x1) == (100 - 24, 160 + 24)  # margin: the largest side, at least 24 px
    assert y1 - y0 >= (x1 - x0) / 2 and y0 <= 50 - 24 and y1 >= 70 + 24  # at most 2:1
    assert view_region(boxes[2:], 640, 360) == (0, 0, 640, 360)
    assert view_region([np.array([1.0, 1.0, 600.0, 300.0])], 640, 360) == (0, 0, 640, 360)  # clipped


def test_render_strip_draws_every_box_in_its_colour(tmp_path):
    groundtruth = moving_square_sequence(tmp_path, "Square", frames=20)
    sequence = otb.load_sequence(tmp_path, "Square")
    boxes = {"one": groundtruth.copy(), "two": _stub_boxes(groundtruth, 4)}
    result = find_divergences(sequence, boxes)
    strip = render_strip(sequence, result.events[0], boxes, result.ious, ("one", "two"))
    assert strip.shape[0] == TITLE + HEADER + PANEL_HEIGHT and strip.dtype == np.uint8
    # Offsets -6, -3, -1, 0, 1, 3, 6 around frame 5, of which frame -1 does not exist: 6 panels.
    assert strip.shape[1] % 6 == 0
    pixels = strip.reshape(-1, 3)
    for colour in (GROUND_TRUTH_COLOUR, *TRACKER_COLOURS):
        assert np.any(np.all(pixels == colour, axis=1)), colour


@needs_shared_data
def test_diverge_on_a_real_run(tmp_path_factory, tmp_path):
    run = harness_run(tmp_path_factory)
    images = tmp_path / "strips"
    done = run_cli(
        "diverge",
        f"{run}:baseline",
        f"{run}:cv-KCF",
        "--images",
        str(images),
        "--json",
        str(tmp_path / "d.json"),
    )
    assert done.returncode == 0, done.stderr
    assert "| sequence | frame | image | lost by | lost since | kept by |" in done.stdout
    found = json.loads((tmp_path / "d.json").read_text())
    assert found["sequences"] == sorted(HARNESS_SEQUENCES, key=str.lower)
    assert found["events"], "KCF keeps none of these targets for 60 frames: expected divergences"
    for event in found["events"]:
        # Re-check each event from the result files and the ground truth, frame by frame.
        gt = otb.load_sequence(SEQUENCES, event["sequence"], max_frames=60).groundtruth
        lost = overlaps(otb.read_boxes(run / event["lost_by"] / f"{event['sequence']}.txt"), gt)
        kept = overlaps(otb.read_boxes(run / event["kept_by"] / f"{event['sequence']}.txt"), gt)
        index = event["index"]
        assert lost[index] < 0.1 <= kept[index] and np.all(lost[index : index + 5] < 0.1)
        earlier = [i for i in range(index) if lost[i] < 0.1 <= kept[i] and np.all(lost[i : i + 5] < 0.1)]
        assert earlier == [] and event["frame"] == index + 1
        since = event["lost_since"]
        assert np.all(lost[since : index + 1] < 0.1) and (since == 0 or lost[since - 1] >= 0.1)
        assert event["iou_lost"][event["window"].index(index)] == lost[index]
        assert f"| {event['sequence']} | {event['frame']} |" in done.stdout
        png = images / f"{event['sequence']}_frame{event['frame']:05d}_{event['lost_by']}-lost.png"
        image = cv2.imread(str(png))
        assert image is not None and image.shape[0] == TITLE + HEADER + PANEL_HEIGHT
    assert f"{len(found['events'])} image strip(s)" in done.stdout

    done = run_cli("diverge", f"{run}:baseline", f"{run}:baseline")
    assert done.returncode == 2 and "same run" in done.stderr
