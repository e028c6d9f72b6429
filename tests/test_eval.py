"""The evaluation harness: OTB metrics on hand-computed cases, dataset I/O, the OpenCV peers, and
one end-to-end run of ``python -m core.eval`` on a truncated shared sequence."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.eval import metrics, otb
from core.eval.metrics import (
    average_scores,
    center_errors,
    evaluate_boxes,
    overlaps,
    precision_curve,
    success_curve,
)
from core.eval.peers import OpenCVPeer, integer_box

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
SEQUENCES = SHARED_DATA / "sequences"
needs_shared_data = pytest.mark.skipif(
    not (SEQUENCES / "Couple").is_dir(), reason=f"shared data not found at {SEQUENCES}"
)


def _random_boxes(n: int, seed: int = 0, integer: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    xy = rng.uniform(1, 200, size=(n, 2))
    wh = rng.uniform(5, 80, size=(n, 2))
    boxes = np.hstack([xy, wh])
    # Integer boxes (as most OTB files hold) make shifted centres exact, so thresholds can be
    # tested at their edge; float boxes exercise rounding (x + w - x need not equal w).
    return np.round(boxes) if integer else boxes


# ---------------------------------------------------------------- metrics


def test_groundtruth_against_itself_gives_auc_20_of_21_and_dp_1():
    gt = _random_boxes(40)
    scores = evaluate_boxes(gt, gt)
    assert scores.dp == 1.0
    assert scores.op == 1.0
    # IoU 1 succeeds at every threshold but the last (1 > 1 is false): 20 of 21 points.
    assert scores.auc == pytest.approx(20 / 21)
    assert scores.success[-1] == 0.0 and np.all(scores.success[:-1] == 1.0)


def test_constant_offset_of_21_px_gives_dp_0_and_20_px_gives_dp_1():
    gt = _random_boxes(25, seed=1, integer=True)
    shifted = gt + np.array([21.0, 0, 0, 0])
    np.testing.assert_allclose(center_errors(shifted, gt), 21.0)
    curve = precision_curve(center_errors(shifted, gt))
    assert curve[20] == 0.0 and curve[21] == 1.0
    assert evaluate_boxes(shifted, gt).dp == 0.0
    # CLE <= threshold is inclusive: exactly 20 px still counts (3-4-5 triangle times 4).
    diagonal = gt + np.array([12.0, 16.0, 0, 0])
    assert evaluate_boxes(diagonal, gt).dp == 1.0
    assert precision_curve(center_errors(diagonal, gt))[19] == 0.0


def test_centres_use_the_pixel_centre_convention():
    # (1, 1, 10, 10) covers pixels 1..10, centre 5.5; (1, 1, 11, 11) covers 1..11, centre 6.
    np.testing.assert_allclose(metrics.centers([[1, 1, 10, 10]]), [[5.5, 5.5]])
    assert center_errors([[1, 1, 11, 11]], [[1, 1, 10, 10]])[0] == pytest.approx(math.hypot(0.5, 0.5))


def test_integer_pixel_iou_cases():
    gt = np.array([[1, 1, 10, 10]] * 4, dtype=float)
    pred = np.array(
        [
            [6, 1, 10, 10],  # half the columns overlap: 50 / 150
            [11, 1, 10, 10],  # pixels 1..10 vs 11..20: touching, no overlap
            [3, 3, 4, 4],  # inside: 16 / 100
            [-4, -4, 10, 10],  # pixels -4..5 overlap 1..5 in both axes: 25 / 175
        ]
    )
    np.testing.assert_allclose(overlaps(pred, gt), [1 / 3, 0.0, 0.16, 25 / 175])


def test_success_threshold_is_strict():
    gt = np.array([[1, 1, 10, 10], [1, 1, 20, 20]], dtype=float)
    pred = np.array([[1, 1, 10, 5], [1, 1, 20, 3]], dtype=float)
    ious = overlaps(pred, gt)
    assert list(ious) == [0.5, 0.15]  # exact in binary after the division
    only_half = success_curve(ious[:1])
    assert only_half[10] == 0.0  # 0.5 > 0.5 is false
    assert only_half[9] == 1.0  # 0.5 > 0.45
    assert evaluate_boxes(pred[:1], gt[:1]).op == 0.0
    only_015 = success_curve(ious[1:])
    assert only_015[3] == 0.0 and only_015[2] == 1.0  # the 0.15 threshold is exactly 0.15


def test_invalid_groundtruth_rows_fail_success_and_pass_precision():
    gt = np.array([[5, 5, 10, 10], [0, 5, 10, 10], [5, 5, 10, 0], [5, 5, 10, 10]], dtype=float)
    far_away = np.array([[5, 5, 10, 10], [300, 300, 10, 10], [300, 300, 10, 10], [5, 5, 10, 10]], dtype=float)
    assert list(metrics.valid_groundtruth(gt)) == [True, False, False, True]
    assert list(center_errors(far_away, gt)[1:3]) == [-1.0, -1.0]
    assert list(overlaps(far_away, gt)[1:3]) == [-1.0, -1.0]
    scores = evaluate_boxes(far_away, gt)
    np.testing.assert_allclose(scores.precision, 1.0)  # -1 <= every threshold, full denominator
    np.testing.assert_allclose(scores.success[:-1], 0.5)  # 2 of 4 frames, the invalid ones fail
    assert scores.auc == pytest.approx(0.5 * 20 / 21)


def test_nan_groundtruth_rows_count_like_invalid_rows():
    # UAV123 marks an absent target with NaN,NaN,NaN,NaN: a failure in success, a success in
    # precision, exactly as OTB's rows with a value <= 0, and without numpy warnings.
    gt = np.array([[5, 5, 10, 10], [np.nan] * 4, [5, np.nan, 10, 10], [5, 5, 10, 10]], dtype=float)
    far_away = np.array([[5, 5, 10, 10], [300, 300, 10, 10], [5, 5, 10, 10], [5, 5, 10, 10]], dtype=float)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert list(metrics.valid_groundtruth(gt)) == [True, False, False, True]
        assert list(overlaps(far_away, gt)) == [1.0, -1.0, -1.0, 1.0]
        assert list(center_errors(far_away, gt)) == [0.0, -1.0, -1.0, 0.0]
        scores = evaluate_boxes(far_away, gt)
    as_invalid = evaluate_boxes(far_away, np.where(np.isnan(gt), 0.0, gt))
    np.testing.assert_array_equal(scores.success, as_invalid.success)
    np.testing.assert_array_equal(scores.precision, as_invalid.precision)
    np.testing.assert_allclose(scores.precision, 1.0)
    np.testing.assert_allclose(scores.success[:-1], 0.5)


def test_non_finite_predictions_never_succeed():
    gt = np.array([[5, 5, 10, 10], [5, 5, 10, 10]], dtype=float)
    pred = np.array([[np.nan, 5, 10, 10], [5, 5, 0, 10]], dtype=float)
    assert np.all(overlaps(pred, gt) == 0.0)
    assert center_errors(pred, gt)[0] == np.inf
    assert evaluate_boxes(pred, gt).auc == 0.0


def test_curves_are_averaged_over_sequences_not_frames():
    long_gt = _random_boxes(10, seed=2)
    short_gt = _random_boxes(2, seed=3)
    perfect = evaluate_boxes(long_gt, long_gt)
    missed = evaluate_boxes(short_gt + np.array([500.0, 500.0, 0, 0]), short_gt)
    overall = average_scores([perfect, missed])
    assert overall.dp == 0.5  # frame-weighted would be 10 / 12
    assert overall.auc == pytest.approx(10 / 21)
    assert overall.sequences == 2


def test_mismatched_lengths_are_an_error():
    with pytest.raises(ValueError):
        evaluate_boxes(_random_boxes(3), _random_boxes(4))


# ---------------------------------------------------------------- dataset I/O


def test_groundtruth_reader_mixed_delimiters(tmp_path):
    path = tmp_path / "groundtruth_rect.txt"
    path.write_text("1,2,3,4\n5\t6 7,8\n  9 10\t11   12  \n\n722.5,308,41,60\n")
    boxes = otb.read_groundtruth(path)
    np.testing.assert_array_equal(boxes, [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [722.5, 308, 41, 60]])
    np.testing.assert_array_equal(otb.to_zero_based(boxes)[0], [0, 1, 3, 4])
    np.testing.assert_array_equal(otb.to_one_based(otb.to_zero_based(boxes)), boxes)


def test_groundtruth_reader_rejects_bad_rows(tmp_path):
    path = tmp_path / "gt.txt"
    path.write_text("1,2,3,4\n1,2,3\n")
    with pytest.raises(ValueError, match=":2:"):
        otb.read_groundtruth(path)


def test_groundtruth_reader_accepts_nan_in_any_case(tmp_path):
    path = tmp_path / "groundtruth_rect.txt"
    path.write_text("1,2,3,4\nNaN,NaN,NaN,NaN\nnan nan nan nan\nNAN\tnAn,NaN,nan\n5,6,7,8\n")
    boxes = otb.read_groundtruth(path)
    assert boxes.shape == (5, 4)
    assert np.all(np.isnan(boxes[1:4]))
    np.testing.assert_array_equal(boxes[[0, 4]], [[1, 2, 3, 4], [5, 6, 7, 8]])


def test_sequence_with_nan_rows_loads_but_a_nan_first_row_is_refused(tmp_path):
    rows = np.array([[3, 2, 5, 6]] * 6, dtype=float)
    rows[2:4] = np.nan
    _make_sequence(tmp_path, "Occluded", 6, rows)
    sequence = otb.load_sequence(tmp_path, "Occluded")
    assert np.isnan(sequence.groundtruth[2:4]).all() and sequence.init_box == (2.0, 1.0, 5.0, 6.0)
    # Starting the evaluated range inside the occlusion leaves nothing to initialise from.
    with pytest.raises(ValueError, match=r"Occluded: the first evaluated frame's ground truth .*NaN"):
        otb.load_sequence(tmp_path, "Occluded", {"eval_frame_range": [3, 6]})
    rows[0] = [3, 2, 0, 6]
    _make_sequence(tmp_path, "Empty", 6, rows)
    with pytest.raises(ValueError, match="no area"):
        otb.load_sequence(tmp_path, "Empty")


def test_result_file_round_trip(tmp_path):
    """Every box reads back as exactly the double that was written, so scores computed from the
    files equal the run's (a rounded file moved thresholds: an error of exactly 1 px came back
    as 1.0000000012)."""
    boxes = _random_boxes(20, seed=4)
    boxes[3] = [10, 20, 30, 40]
    boxes[4] = [100.5 + 1e-12, 0.1 + 0.2, -0.0, 7.25]
    path = tmp_path / "tracker" / "Seq.txt"
    otb.write_results(path, boxes)
    lines = path.read_text().splitlines()
    assert len(lines) == 20 and lines[3] == "10,20,30,40"
    assert np.array_equal(otb.read_boxes(path), boxes)


def _make_sequence(root: Path, name: str, n_images: int, gt_rows: np.ndarray) -> None:
    image = np.full((24, 32, 3), 128, np.uint8)
    (root / name / "img").mkdir(parents=True)
    for i in range(1, n_images + 1):
        cv2.imwrite(str(root / name / "img" / f"{i:04d}.jpg"), image)
    otb.write_results(root / name / otb.GROUNDTRUTH_FILE, gt_rows)


def test_load_sequence_ranges_manifest_and_truncation(tmp_path):
    rows = np.array([[i, 2, 5, 6] for i in range(1, 9)], dtype=float)
    _make_sequence(tmp_path, "Full", 8, rows)  # one box per image
    _make_sequence(tmp_path, "Late", 8, rows[2:6])  # boxes only for frames 3..6, like OTB's David
    (tmp_path / "not-a-sequence").mkdir()
    assert otb.list_sequences(tmp_path) == ["Full", "Late"]

    plain = otb.load_sequence(tmp_path, "Full", {"attributes": ["SV", "OCC"]})
    assert len(plain) == 8 and plain.attributes == ["SV", "OCC"]
    assert plain.init_box == (0.0, 1.0, 5.0, 6.0)

    ranged = otb.load_sequence(tmp_path, "Full", {"eval_frame_range": [3, 6]})
    assert [p.name for p in ranged.frame_paths] == ["0003.jpg", "0004.jpg", "0005.jpg", "0006.jpg"]
    np.testing.assert_array_equal(ranged.groundtruth, rows[2:6])

    late = otb.load_sequence(tmp_path, "Late", {"eval_frame_range": [3, 6]}, max_frames=3)
    assert [p.name for p in late.frame_paths] == ["0003.jpg", "0004.jpg", "0005.jpg"]
    np.testing.assert_array_equal(late.groundtruth, rows[2:5])

    with pytest.raises(ValueError, match="eval_frame_range"):
        otb.load_sequence(tmp_path, "Late")  # 8 images, 4 boxes, no range given
    frames = otb.decode_frames(late)
    assert len(frames) == 3 and frames[0].shape == (24, 32, 3) and frames[0].dtype == np.uint8


def test_manifest_discovery(tmp_path):
    (tmp_path / "sequences").mkdir()
    assert otb.find_manifest(tmp_path / "sequences") is None
    (tmp_path / "manifest.json").write_text(json.dumps({"sequences": [{"name": "A", "attributes": ["IV"]}]}))
    found = otb.find_manifest(tmp_path / "sequences")
    assert found == tmp_path / "manifest.json"
    assert otb.load_manifest(found)["A"]["attributes"] == ["IV"]


# ---------------------------------------------------------------- peers


def test_integer_box_rounds_half_up():
    assert integer_box((722.5 - 1, 307.0, 40.6, 59.4)) == (722, 307, 41, 59)
    assert integer_box((0.2, 0.49, 0.3, 2.5)) == (0, 0, 1, 3)


def test_opencv_peer_is_a_single_object_tracker_and_a_failed_update_keeps_the_last_box():
    from core.interface import SingleObjectTracker
    from core.result import TrackResult, TrackState

    rng = np.random.default_rng(0)
    textured = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    peer = OpenCVPeer("cv-CSRT")
    assert isinstance(peer, SingleObjectTracker)
    start = peer.init(textured, (40.4, 30.6, 30.0, 20.0))
    assert isinstance(start, TrackResult)
    assert (start.box, start.state, start.confidence, start.scale, start.age) == (
        (40.4, 30.6, 30.0, 20.0),
        TrackState.INITIALIZED,
        1.0,
        1.0,
        0,
    )
    tracked = peer.update(textured)  # same frame: a real update succeeds
    assert peer.failures == 0 and all(isinstance(v, float) for v in tracked.box)
    assert abs(tracked.box[0] - start.box[0]) <= 2 and abs(tracked.box[1] - start.box[1]) <= 2
    assert (tracked.state, tracked.confidence, tracked.psr, tracked.model_updated) == (
        TrackState.TRACKING,
        1.0,
        0.0,
        True,
    )
    assert tracked.age == 1 and tracked.frames_since_confident == 0
    w, h = tracked.box[2:]
    assert tracked.scale == pytest.approx(math.sqrt(w * h / (30.0 * 20.0)))
    # CSRT reports failure on a blank frame; the harness must keep the previous box, not (0,0,0,0).
    failed = peer.update(np.zeros_like(textured))
    assert failed.box == tracked.box and failed.scale == tracked.scale
    assert (failed.state, failed.confidence, failed.model_updated) == (TrackState.LOST, 0.0, False)
    assert failed.age == 2 and failed.frames_since_confident == 1
    assert peer.failures == 1


def test_unknown_peer_is_rejected():
    with pytest.raises(ValueError, match="cv-CSRT"):
        OpenCVPeer("cv-MOSSE")


# ---------------------------------------------------------------- command line, end to end


def _run_cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "core.eval", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


@needs_shared_data
def test_cli_end_to_end_on_a_truncated_shared_sequence(tmp_path):
    out = tmp_path / "eval"
    done = _run_cli(
        "--sequences",
        str(SEQUENCES),
        "--peer",
        "cv-KCF",
        "--sequence",
        "Couple",
        "--max-frames",
        "30",
        "--threads",
        "1",
        "--out",
        str(out),
    )
    assert done.returncode == 0, done.stderr
    assert "| cv-KCF |" in done.stdout and "Couple / cv-KCF" in done.stderr  # table, progress bar

    report = json.loads((out / "report.json").read_text())
    assert report["machine"]["threads"] == 1
    assert report["machine"]["thread_environment"]["OMP_NUM_THREADS"] == "1"
    assert report["machine"]["cv2_num_threads"] == 1
    kcf = report["trackers"]["cv-KCF"]
    run = kcf["sequences"]["Couple"]
    assert run["frames"] == 30 and run["seconds"] > 0 and run["cpu_seconds"] > 0
    assert run["fps"] == pytest.approx(30 / run["seconds"])
    assert run["cpu_fps"] == pytest.approx(30 / run["cpu_seconds"])
    # One thread, pinned: the process cannot burn much more CPU than wall-clock time.
    assert run["cpu_seconds"] < 1.5 * run["seconds"] + 0.05
    assert 0.0 <= run["auc"] <= 20 / 21 and 0.0 <= run["dp"] <= 1.0
    assert len(run["precision_curve"]) == 51 and len(run["success_curve"]) == 21
    assert kcf["overall"]["auc"] == pytest.approx(run["auc"])  # one sequence: overall = it
    assert set(kcf["attributes"]) == {"SV", "DEF", "FM", "OPR", "BC"}  # from the shared manifest

    # The result file is 1-based, starts at the ground truth, and re-scores to the reported numbers.
    result_file = out / "cv-KCF" / "Couple.txt"
    boxes = otb.read_boxes(result_file)
    gt = otb.read_groundtruth(SEQUENCES / "Couple" / "groundtruth_rect.txt")[:30]
    assert boxes.shape == (30, 4)
    np.testing.assert_allclose(boxes[0], gt[0])
    rescored = evaluate_boxes(boxes, gt)
    assert rescored.auc == pytest.approx(run["auc"], abs=1e-3)
    assert rescored.dp == pytest.approx(run["dp"], abs=1e-3)

    for kind in ("precision", "success"):
        for group in ("ALL", "SV"):
            png = out / "plots" / f"{kind}_{group}.png"
            assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
            assert cv2.imread(str(png)).shape[0] > 100
    headline, states = (out / "summary.md").read_text().split("## What the state means")
    assert headline.count("| cv-KCF |") == 1  # one row in the headline table
    row = next(line for line in states.splitlines() if line.startswith("| cv-KCF |")).split("|")
    tracking, lost, without = int(row[2]), int(row[4]), int(row[6])
    assert tracking + lost == 29 and without <= 29  # KCF reports tracking or lost for its 29 updates


def test_cli_rejects_unusable_preset_and_unknown_sequence(tmp_path):
    # Whether or not the tracker core imports yet, a preset that cannot run stops with a reason.
    done = _run_cli("--sequences", str(tmp_path), "--preset", "no-such-preset", "--out", str(tmp_path / "o"))
    assert done.returncode == 2
    assert "--preset no-such-preset" in done.stderr
    if SEQUENCES.is_dir():
        done = _run_cli(
            "--sequences",
            str(SEQUENCES),
            "--peer",
            "cv-KCF",
            "--sequence",
            "Nope",
            "--out",
            str(tmp_path / "o"),
        )
        assert done.returncode == 2 and "Nope" in done.stderr
    assert not (tmp_path / "o" / "report.json").exists()


@needs_shared_data
def test_our_preset_through_the_harness():
    # The harness side is ours; the tracker behind it belongs to the core, so skip (saying why)
    # until `from core import Tracker, TrackerConfig` works.
    from core import Tracker
    from core.eval.ours import TrackerUnavailableError, build_tracker, check_config
    from core.eval.runner import run_on_sequence
    from core.eval.specs import OURS, TrackerSpec
    from core.interface import SingleObjectTracker

    try:
        check_config({"preset": "baseline"})
    except TrackerUnavailableError as exc:
        pytest.skip(str(exc))
    # The harness drives core.Tracker itself, through the protocol.
    tracker = build_tracker({"preset": "baseline"})
    assert type(tracker) is Tracker and isinstance(tracker, SingleObjectTracker)
    sequence = otb.load_sequence(SEQUENCES, "Couple", max_frames=12)
    run = run_on_sequence(
        TrackerSpec(OURS, "baseline", {"preset": "baseline"}), sequence, otb.decode_frames(sequence)
    )
    assert run.boxes.shape == (12, 4) and np.all(np.isfinite(run.boxes))
    np.testing.assert_allclose(run.boxes[0], sequence.groundtruth[0])  # 1-based in, 1-based out
    assert run.seconds > 0 and sum(run.stats["states"].values()) == 11  # one state per update
    assert set(run.stats["states"]) <= {"tracking", "uncertain", "lost"}
    # Twelve easy frames of Couple: a working tracker stays on the target.
    assert run.scores.dp > 0.5
