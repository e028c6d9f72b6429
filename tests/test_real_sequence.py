"""The tracker on one real shared sequence (OTB Crossing, 120 frames), with a loose DP bound."""

import cv2
import numpy as np
import pytest

from core import Tracker, TrackerConfig

from helpers.data import SEQUENCES_DIR

SEQUENCE = SEQUENCES_DIR / "Crossing"

pytestmark = pytest.mark.skipif(
    not (SEQUENCE / "groundtruth_rect.txt").exists(),
    reason=f"shared data absent: {SEQUENCE} (clone shared/ beside the repo to run this test)",
)


def _load():
    frames = [cv2.imread(str(p)) for p in sorted((SEQUENCE / "img").glob("*.jpg"))]
    truth = np.loadtxt(SEQUENCE / "groundtruth_rect.txt", delimiter=",")
    truth[:, :2] -= 1  # OTB files are 1-based
    return frames, truth


@pytest.mark.parametrize("preset", ["baseline", "full"])
def test_distance_precision_on_crossing(preset):
    frames, truth = _load()
    tracker = Tracker(TrackerConfig(preset=preset))
    boxes = [tracker.init(frames[0], tuple(truth[0])).box]
    boxes += [tracker.update(frame).box for frame in frames[1:]]
    boxes = np.array(boxes)
    centre = boxes[:, :2] + boxes[:, 2:] / 2
    centre_gt = truth[:, :2] + truth[:, 2:] / 2
    error = np.linalg.norm(centre - centre_gt, axis=1)
    dp = float(np.mean(error <= 20))
    assert dp >= 0.8, f"{preset}: DP@20px {dp:.2f} on Crossing"
