"""Paired statistics over sequences: mean and median difference, wins/losses/ties, and a
percentile-bootstrap confidence interval of the mean.

The bootstrap resamples *sequences* (the unit the OTB mean is taken over) with replacement,
10 000 times, from a fixed seed: the same differences always give the same interval.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

RESAMPLES = 10_000
SEED = 20269  # fixed so that every comparison is reproducible; any value would do
CONFIDENCE = 0.90
TIE_POINTS = 0.5  # |Δ| below half a point (AUC or DP, in percentage points) is a tie


def bootstrap_mean_interval(
    values, resamples: int = RESAMPLES, seed: int = SEED, confidence: float = CONFIDENCE
) -> tuple[float, float]:
    """Percentile interval of the mean of ``values`` over ``resamples`` bootstrap resamples."""
    data = np.asarray(values, dtype=np.float64)
    if data.ndim != 1 or data.size == 0:
        raise ValueError("need a non-empty 1-D array of values")
    rng = np.random.default_rng(seed)
    means = data[rng.integers(0, data.size, size=(resamples, data.size))].mean(axis=1)
    tail = 100.0 * (1.0 - confidence) / 2.0
    low, high = np.percentile(means, [tail, 100.0 - tail])
    return float(low), float(high)


@dataclass(frozen=True)
class PairedSummary:
    """B − A over a set of sequences, in percentage points."""

    sequences: int
    mean: float
    median: float
    wins: int  # B better by at least TIE_POINTS
    losses: int  # B worse by at least TIE_POINTS
    ties: int
    interval: tuple[float, float]  # bootstrap CONFIDENCE interval of the mean

    def to_dict(self) -> dict:
        return {**asdict(self), "interval": list(self.interval), "confidence": CONFIDENCE}


def paired_summary(differences) -> PairedSummary:
    """Summarise per-sequence differences B − A (percentage points)."""
    data = np.asarray(differences, dtype=np.float64)
    if data.size == 0:
        raise ValueError("no sequences to summarise")
    return PairedSummary(
        sequences=int(data.size),
        mean=float(data.mean()),
        median=float(np.median(data)),
        wins=int(np.sum(data >= TIE_POINTS)),
        losses=int(np.sum(data <= -TIE_POINTS)),
        ties=int(np.sum(np.abs(data) < TIE_POINTS)),
        interval=bootstrap_mean_interval(data),
    )
