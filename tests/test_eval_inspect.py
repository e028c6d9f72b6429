"""`python -m core.eval inspect`: the per-frame internals of one tracker, as a table and PNGs.
Runs on the golden Crossing clip in tests/golden/sequences (no shared data needed)."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
from eval_support import run_cli

CLIPS = Path(__file__).resolve().parent / "golden" / "sequences"


def test_inspect_prints_the_chosen_frames_and_writes_a_panel_each(tmp_path):
    out = tmp_path / "inspect"
    done = run_cli(
        "inspect", "--sequences", str(CLIPS), "--sequence", "Crossing", "--preset", "full",
        "--frames", "3:5", "--out", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    rows = [line for line in done.stdout.splitlines() if line.startswith("| ") and line[2].isdigit()]
    assert [int(r.split("|")[1]) for r in rows] == [3, 4, 5]
    assert all("tracking" in r for r in rows)  # an easy clip: the target is tracked throughout
    panels = sorted(out.glob("full_*.png"))
    assert [p.name for p in panels] == ["full_00003.png", "full_00004.png", "full_00005.png"]
    image = cv2.imread(str(panels[0]))
    assert image is not None and image.shape[1] >= 160 * 4  # region + response + weight, mask, attention
    frames = json.loads((out / "full_Crossing.json").read_text())
    assert [f["frame"] for f in frames] == [3, 4, 5] and all(f["iou"] > 0.3 for f in frames)


def test_inspect_refuses_frames_outside_the_sequence_and_two_trackers():
    bad = run_cli(
        "inspect", "--sequences", str(CLIPS), "--sequence", "Crossing", "--preset", "full", "--frames", "5:99"
    )
    assert bad.returncode == 2 and "--frames 5:99" in bad.stderr
    two = run_cli(
        "inspect",
        "--sequences",
        str(CLIPS),
        "--sequence",
        "Crossing",
        "--preset",
        "full",
        "--preset",
        "baseline",
    )
    assert two.returncode == 2 and "exactly one" in two.stderr
