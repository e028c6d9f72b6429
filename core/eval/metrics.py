"""OTB one-pass-evaluation metrics, exactly as ALGORITHM.md §5.3-5.4 (OTB toolkit = pysot).

* Centre location error with centres ``x + (w - 1) / 2``, ``y + (h - 1) / 2``.
* Precision curve over 0, 1, ..., 50 px, success if ``CLE <= θ``; DP = value at 20 px.
* IoU of integer-pixel boxes: intersection width ``min(x1 + w1, x2 + w2) - max(x1, x2)``.
* Success curve over ``0:0.05:1`` (21 points), success if ``IoU > θ`` (strict);
  AUC = mean of the 21 values; OP = value at 0.5.
* A ground-truth row is valid only if all four numbers are > 0. Invalid rows get IoU = -1 and
  CLE = -1 and stay in the denominator: a failure in the success plot, a success in precision.
  A row of NaN (an absent target, as UAV123 writes it) is invalid too: NaN > 0 is false.
* Curves are averaged over sequences, not frames.

All boxes are (N, 4) arrays ``x, y, w, h`` in one convention (both 1-based, as the files are).
A prediction that is not finite never succeeds (IoU 0, CLE inf); the toolkit does not repair
predictions, so neither do we.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PRECISION_THRESHOLDS = np.arange(51, dtype=np.float64)  # pixels
# i / 20 is exactly the nearest double to each threshold (np.arange(0, 1.05, 0.05) is not:
# its 0.15 is 0.15000000000000002), so an IoU of exactly 0.15 is compared against 0.15.
SUCCESS_THRESHOLDS = np.arange(21, dtype=np.float64) / 20.0
DP_THRESHOLD_INDEX = 20  # 20 px
OP_THRESHOLD_INDEX = 10  # IoU 0.5


def _as_boxes(boxes, name: str) -> np.ndarray:
    array = np.asarray(boxes, dtype=np.float64)
    if array.ndim == 1 and array.shape == (4,):
        array = array[None, :]
    if array.ndim != 2 or array.shape[1] != 4:
        raise ValueError(f"{name}: expected (N, 4) boxes, got shape {array.shape}")
    return array


def _check_pair(predicted, groundtruth) -> tuple[np.ndarray, np.ndarray]:
    pred = _as_boxes(predicted, "predicted")
    gt = _as_boxes(groundtruth, "groundtruth")
    if len(pred) != len(gt):
        raise ValueError(f"{len(pred)} predicted boxes for {len(gt)} ground-truth boxes")
    return pred, gt


def valid_groundtruth(groundtruth) -> np.ndarray:
    """Boolean mask of OTB-valid ground-truth rows: all four numbers > 0 (so NaN rows are invalid)."""
    gt = _as_boxes(groundtruth, "groundtruth")
    return np.all(gt > 0, axis=1)


def centers(boxes) -> np.ndarray:
    """(N, 2) box centres ``x + (w - 1) / 2, y + (h - 1) / 2`` (the pixel-centre convention)."""
    b = _as_boxes(boxes, "boxes")
    return np.stack([b[:, 0] + (b[:, 2] - 1) / 2.0, b[:, 1] + (b[:, 3] - 1) / 2.0], axis=1)


def center_errors(predicted, groundtruth) -> np.ndarray:
    """Per-frame centre location error in pixels; -1 where the ground truth is invalid."""
    pred, gt = _check_pair(predicted, groundtruth)
    with np.errstate(invalid="ignore"):
        errors = np.linalg.norm(centers(pred) - centers(gt), axis=1)
    errors[~np.isfinite(errors)] = np.inf
    errors[~valid_groundtruth(gt)] = -1.0
    return errors


def overlaps(predicted, groundtruth) -> np.ndarray:
    """Per-frame IoU of integer-pixel boxes; -1 where the ground truth is invalid."""
    pred, gt = _check_pair(predicted, groundtruth)
    with np.errstate(invalid="ignore"):
        width = np.minimum(pred[:, 0] + pred[:, 2], gt[:, 0] + gt[:, 2]) - np.maximum(pred[:, 0], gt[:, 0])
        height = np.minimum(pred[:, 1] + pred[:, 3], gt[:, 1] + gt[:, 3]) - np.maximum(pred[:, 1], gt[:, 1])
        intersection = np.clip(width, 0, None) * np.clip(height, 0, None)
        union = pred[:, 2] * pred[:, 3] + gt[:, 2] * gt[:, 3] - intersection
        iou = np.where(union > 0, intersection / np.where(union > 0, union, 1.0), 0.0)
    degenerate = ~np.all(np.isfinite(pred), axis=1) | (pred[:, 2] <= 0) | (pred[:, 3] <= 0)
    iou[degenerate | ~np.isfinite(iou)] = 0.0
    # Float rounding in x + w - x can push a perfect match just above 1, which would then pass
    # the strict 1.0 threshold; the toolkits clip to [0, 1] for the same reason.
    np.clip(iou, 0.0, 1.0, out=iou)
    iou[~valid_groundtruth(gt)] = -1.0
    return iou


def precision_curve(errors, thresholds=PRECISION_THRESHOLDS) -> np.ndarray:
    """Fraction of frames with ``CLE <= θ`` for each threshold (invalid frames, -1, succeed)."""
    errors = np.asarray(errors, dtype=np.float64)
    if errors.size == 0:
        raise ValueError("no frames")
    return (errors[None, :] <= np.asarray(thresholds, dtype=np.float64)[:, None]).mean(axis=1)


def success_curve(ious, thresholds=SUCCESS_THRESHOLDS) -> np.ndarray:
    """Fraction of frames with ``IoU > θ`` (strict) for each threshold (invalid frames fail)."""
    ious = np.asarray(ious, dtype=np.float64)
    if ious.size == 0:
        raise ValueError("no frames")
    return (ious[None, :] > np.asarray(thresholds, dtype=np.float64)[:, None]).mean(axis=1)


@dataclass
class Scores:
    """Curves and the three headline numbers (fractions in [0, 1]) of one or more sequences."""

    precision: np.ndarray  # 51 values over PRECISION_THRESHOLDS
    success: np.ndarray  # 21 values over SUCCESS_THRESHOLDS
    sequences: int = 1

    @property
    def dp(self) -> float:
        """Distance precision at 20 px."""
        return float(self.precision[DP_THRESHOLD_INDEX])

    @property
    def auc(self) -> float:
        """Success AUC: the mean of the 21 success values."""
        return float(np.mean(self.success))

    @property
    def op(self) -> float:
        """Overlap precision: success at IoU 0.5."""
        return float(self.success[OP_THRESHOLD_INDEX])

    def to_dict(self, with_curves: bool = True) -> dict:
        out: dict[str, float | int | list[float]] = {
            "dp": self.dp,
            "auc": self.auc,
            "op": self.op,
            "sequences": self.sequences,
        }
        if with_curves:
            out["precision_curve"] = [float(v) for v in self.precision]
            out["success_curve"] = [float(v) for v in self.success]
        return out


def evaluate_boxes(predicted, groundtruth) -> Scores:
    """Score one sequence's predicted boxes against its ground truth."""
    return Scores(
        precision=precision_curve(center_errors(predicted, groundtruth)),
        success=success_curve(overlaps(predicted, groundtruth)),
    )


def average_scores(per_sequence: list[Scores]) -> Scores:
    """Average the curves over sequences (OTB: each sequence weighs the same, not each frame)."""
    if not per_sequence:
        raise ValueError("no sequences to average")
    return Scores(
        precision=np.mean([s.precision for s in per_sequence], axis=0),
        success=np.mean([s.success for s in per_sequence], axis=0),
        sequences=sum(s.sequences for s in per_sequence),
    )
