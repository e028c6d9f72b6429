"""Helpers shared by the evaluation-harness tests (test_eval_*.py): the shared data's location, the
command line in a subprocess, and small synthetic OTB-layout sequences a tracker can follow."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from core.eval import otb

REPO = Path(__file__).resolve().parents[1]
SEQUENCES = REPO.parent / "shared" / "data" / "sequences"
needs_shared_data = pytest.mark.skipif(
    not (SEQUENCES / "Couple").is_dir(), reason=f"shared data not found at {SEQUENCES}"
)


def run_cli(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m core.eval ARGS`` in a child process (so thread pinning and exit codes are real)."""
    return subprocess.run(
        [sys.executable, "-m", "core.eval", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def moving_square_sequence(
    root: Path,
    name: str,
    frames: int = 12,
    size: tuple[int, int] = (160, 120),
    step: int = 2,
    nan_rows: tuple[int, ...] = (),
) -> np.ndarray:
    """Write a sequence of a textured square drifting right over a textured background; returns
    its 1-based ground truth (rows in ``nan_rows`` written as NaN: target absent)."""
    rng = np.random.default_rng(7)
    width, height = size
    background = rng.integers(0, 120, (height, width, 3), dtype=np.uint8)
    target = rng.integers(120, 256, (24, 24, 3), dtype=np.uint8)
    (root / name / "img").mkdir(parents=True)
    rows = []
    for index in range(frames):
        x, y = 20 + step * index, 40
        image = background.copy()
        image[y : y + 24, x : x + 24] = target
        cv2.imwrite(str(root / name / "img" / f"{index + 1:04d}.jpg"), image, [cv2.IMWRITE_JPEG_QUALITY, 95])
        rows.append([x + 1, y + 1, 24, 24] if index not in nan_rows else [np.nan] * 4)
    groundtruth = np.asarray(rows, dtype=np.float64)
    otb.write_results(root / name / otb.GROUNDTRUTH_FILE, groundtruth)
    return groundtruth


_HARNESS_RUNS: dict[str, Path] = {}
HARNESS_SEQUENCES = ("Couple", "Crossing", "Girl")
HARNESS_FRAMES = 60


def harness_run(tmp_path_factory) -> Path:
    """One real ``run`` (baseline and cv-KCF on three shared sequences, 60 frames, --jobs 2), made
    once per test session and shared by the compare and diverge tests. KCF loses these targets
    early (its AUC on Couple is 5), so the two trackers diverge."""
    if "run" not in _HARNESS_RUNS:
        out = tmp_path_factory.mktemp("harness") / "run"
        args = ["--sequences", str(SEQUENCES), "--preset", "baseline", "--peer", "cv-KCF"]
        for name in HARNESS_SEQUENCES:
            args += ["--sequence", name]
        done = run_cli(*args, "--max-frames", str(HARNESS_FRAMES), "--jobs", "2", "--out", str(out))
        assert done.returncode == 0, done.stderr
        _HARNESS_RUNS["run"] = out
    return _HARNESS_RUNS["run"]
