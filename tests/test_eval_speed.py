"""``python -m core.eval speed``: update-only timing interleaved with cv-CSRT."""

from __future__ import annotations

import json

import numpy as np
import pytest
from eval_support import SEQUENCES, moving_square_sequence, needs_shared_data, run_cli

from core.eval import otb
from core.eval.specs import PEER, TrackerSpec
from core.eval.speed import CLOCKS, overall, rotation, time_interleaved


def test_the_order_rotates_every_frame():
    assert [rotation(["a", "b"], step) for step in range(3)] == [["a", "b"], ["b", "a"], ["a", "b"]]
    orders = [rotation(["a", "b", "c"], step) for step in range(3)]
    assert orders == [["a", "b", "c"], ["b", "c", "a"], ["c", "a", "b"]]
    for position in range(3):  # every tracker takes every place equally often
        assert sorted(order[position] for order in orders) == ["a", "b", "c"]


def test_interleaved_timing_of_two_real_trackers(tmp_path):
    moving_square_sequence(tmp_path, "Square", frames=9)
    sequence = otb.load_sequence(tmp_path, "Square")
    specs = [TrackerSpec(PEER, "cv-KCF"), TrackerSpec(PEER, "cv-CSRT")]
    timing = time_interleaved(specs, sequence, otb.decode_frames(sequence))
    assert timing.updates == 8
    for name in ("cv-KCF", "cv-CSRT"):
        for clock in CLOCKS:
            values = timing.times[name][clock]
            assert values.shape == (8,) and np.all(values >= 0) and values.sum() > 0
    assert timing.ratio("cv-CSRT", "cpu") == 1.0
    assert timing.ratio("cv-KCF", "wall") == pytest.approx(
        timing.times["cv-CSRT"]["wall"].sum() / timing.times["cv-KCF"]["wall"].sum()
    )
    summary = overall("cv-KCF", [timing, timing])
    assert summary.updates == 16 and summary.ratio_all["cpu"] == pytest.approx(timing.ratio("cv-KCF", "cpu"))
    assert summary.ratio_median["cpu"] == pytest.approx(timing.ratio("cv-KCF", "cpu"))


def test_speed_needs_csrt(tmp_path):
    done = run_cli("speed", "--sequences", str(tmp_path), "--preset", "baseline", "--peer", "cv-KCF")
    assert done.returncode == 2 and "add --peer cv-CSRT" in done.stderr


@needs_shared_data
def test_speed_command_on_a_short_subset(tmp_path):
    done = run_cli(
        "speed",
        "--sequences",
        str(SEQUENCES),
        "--preset",
        "baseline",
        "--variant",
        's1={"preset": "baseline", "num_scales": 1}',
        "--sequence",
        "Couple",
        "--sequence",
        "Girl",
        "--max-frames",
        "16",
        "--json",
        str(tmp_path / "speed.json"),
    )
    assert done.returncode == 0, done.stderr
    assert "| baseline |" in done.stdout and "| s1 |" in done.stdout and "| Couple (15) |" in done.stdout
    assert "90/90" in done.stderr  # the progress bar: 3 trackers x 2 sequences x 15 updates
    report = json.loads((tmp_path / "speed.json").read_text())
    assert set(report["overall"]) == {"baseline", "s1", "cv-CSRT"}
    assert report["trackers"]["s1"]["config"]["num_scales"] == 1
    for name in ("Couple", "Girl"):
        sequence = report["sequences"][name]
        assert sequence["updates"] == 15
        seconds = sequence["seconds"]
        for tracker in ("baseline", "s1"):
            for clock in CLOCKS:
                assert sequence["ratio"][tracker][clock] == pytest.approx(
                    seconds["cv-CSRT"][clock] / seconds[tracker][clock]
                )
    baseline = report["overall"]["baseline"]
    assert baseline["updates"] == 30
    ratios = [report["sequences"][n]["ratio"]["baseline"]["cpu"] for n in ("Couple", "Girl")]
    assert baseline["ratio_median"]["cpu"] == pytest.approx(np.median(ratios))
    # One thread, pinned: (nearly) all of the process's CPU time is on the calling thread.
    assert baseline["thread_share"] > 0.9
