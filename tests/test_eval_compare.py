"""``python -m core.eval compare``: paired statistics, the fixed split, dataset groups, the verdict."""

from __future__ import annotations

import json
import random

import numpy as np
import pytest
from eval_support import SEQUENCES, harness_run, needs_shared_data, run_cli

from core.eval import otb
from core.eval.compare import ADOPT, NEUTRAL, REJECT, compare_runs, decide
from core.eval.saved import SavedRunError, load_saved_run
from core.eval.splits import dataset_group, two_way_split
from core.eval.stats import PairedSummary, bootstrap_mean_interval, paired_summary

# ---------------------------------------------------------------- statistics


def test_bootstrap_interval_of_a_constant_is_that_constant():
    assert bootstrap_mean_interval([2.5] * 7) == (2.5, 2.5)


def test_bootstrap_is_reproducible_and_agrees_with_the_normal_approximation():
    values = np.random.default_rng(1).normal(1.0, 4.0, size=26)
    low, high = bootstrap_mean_interval(values)
    assert (low, high) == bootstrap_mean_interval(values.copy())  # fixed seed
    assert low < values.mean() < high
    # With 26 values the mean's bootstrap distribution is close to normal with the plug-in sd.
    half_width = 1.6449 * values.std() / np.sqrt(values.size)
    assert (high - low) / 2 == pytest.approx(half_width, rel=0.08)
    assert bootstrap_mean_interval(values, seed=2) != (low, high)  # the seed is really used


def test_paired_summary_counts_ties_below_half_a_point():
    summary = paired_summary([0.5, 0.49, -0.49, -0.5, 3.0, -12.0])
    assert (summary.wins, summary.losses, summary.ties) == (2, 2, 2)
    assert summary.sequences == 6
    assert summary.mean == pytest.approx(-9.0 / 6) and summary.median == pytest.approx(0.0)
    with pytest.raises(ValueError):
        paired_summary([])


def _summary(mean: float, low: float, high: float) -> PairedSummary:
    return PairedSummary(10, mean, mean, 0, 0, 0, (low, high))


def test_verdict_rules():
    gain, halves_gain = _summary(2.0, 0.4, 3.6), [_summary(1.0, -1, 3), _summary(3.0, 1, 5)]
    assert decide(gain, halves_gain)[0] == ADOPT
    verdict, reason = decide(gain, [_summary(4.0, 1, 7), _summary(-0.1, -2, 2)])
    assert verdict == REJECT and "not both halves gain" in reason and "half 2 -0.10" in reason
    assert decide(_summary(0.5, -0.7, 1.9), halves_gain)[0] == NEUTRAL
    assert decide(_summary(0.5, 0.0, 1.9), halves_gain)[0] == NEUTRAL  # the interval touches 0
    verdict, reason = decide(_summary(-2.0, -3.5, -0.6), halves_gain)
    assert verdict == REJECT and "below 0" in reason
    assert decide(gain, [_summary(1.0, 1, 1)])[0] == REJECT  # one sequence: no two halves


# ---------------------------------------------------------------- groups and the split


def test_dataset_groups():
    for dataset, group in [
        ("OTB-2015", "OTB-style"),
        ("OTB-2013", "OTB-style"),
        ("UAV123@10fps", "aerial"),
        ("UAV123", "aerial"),
        ("DTB70", "aerial"),
        ("UAVDT (SOT)", "aerial"),
        ("VOT2015/2016", "other"),
        ("GOT-10k", "other"),
        (None, "unknown"),
        ("", "unknown"),
    ]:
        assert dataset_group(dataset) == group, dataset


def test_two_way_split_deals_each_group_alternately_and_ignores_input_order():
    groups = {f"otb{i}": "OTB-style" for i in range(7)} | {f"uav{i}": "aerial" for i in range(4)}
    groups["vot"] = "other"
    split = two_way_split(groups)
    shuffled = list(groups.items())
    random.Random(3).shuffle(shuffled)
    assert two_way_split(dict(shuffled)) == split
    for group, count in (("OTB-style", 7), ("aerial", 4), ("other", 1)):
        halves = [split[n] for n in groups if groups[n] == group]
        assert len(halves) == count and abs(halves.count(1) - halves.count(2)) <= 1
    assert abs(list(split.values()).count(1) - list(split.values()).count(2)) <= 1
    assert [split[f"otb{i}"] for i in range(7)] == [1, 2, 1, 2, 1, 2, 1]


@pytest.mark.skipif(not (SEQUENCES.parent / "manifest.json").is_file(), reason="shared manifest not found")
def test_the_split_of_the_26_dev_sequences_is_fixed():
    manifest = otb.load_manifest(SEQUENCES.parent / "manifest.json")
    if len(manifest) != 26:
        pytest.skip(f"the shared manifest lists {len(manifest)} sequences, not the 26 this pins")
    split = two_way_split({name: dataset_group(entry.get("dataset")) for name, entry in manifest.items()})
    half_1 = sorted((n for n, h in split.items() if h == 1), key=str.lower)
    assert half_1 == [
        "Animal1",
        "bag",
        "Biker",
        "CarDark",
        "ClifBar",
        "Crossing",
        "Dog1",
        "Freeman1",
        "Human9",
        "Jogging-2",
        "S0601",
        "Skiing",
        "truck2",
    ]


# ---------------------------------------------------------------- comparing saved runs


def _saved_run(folder, scores: dict[str, dict[str, tuple[float, float, int]]], datasets=None) -> None:
    """A run folder as the harness writes it (only the fields compare reads): tracker -> sequence
    -> (auc, dp, frames)."""
    folder.mkdir(parents=True)
    trackers = {
        tracker: {
            "sequences": {
                seq: {"auc": auc, "dp": dp, "frames": frames, "dataset": (datasets or {}).get(seq)}
                for seq, (auc, dp, frames) in per_sequence.items()
            }
        }
        for tracker, per_sequence in scores.items()
    }
    (folder / "report.json").write_text(json.dumps({"report_version": 2, "trackers": trackers}))


def test_compare_pairs_common_sequences_and_lists_the_rest(tmp_path):
    datasets = {f"s{i}": "OTB-2015" for i in range(1, 8)} | {"u1": "DTB70", "u2": "UAV123@10fps"}
    a = {f"s{i}": (0.50, 0.70, 100) for i in range(1, 7)} | {"u1": (0.40, 0.5, 50), "u2": (0.30, 0.4, 50)}
    b = {f"s{i}": (0.51, 0.70, 100) for i in range(2, 8)} | {"u1": (0.55, 0.8, 50), "u2": (0.18, 0.2, 50)}
    b["s3"] = (0.9, 0.9, 90)  # other frames (a --max-frames run): not comparable
    _saved_run(tmp_path / "A", {"old": a}, datasets)
    _saved_run(tmp_path / "B", {"new": b, "other": b}, datasets)
    comparison = compare_runs(load_saved_run(str(tmp_path / "A")), load_saved_run(f"{tmp_path / 'B'}:new"))

    assert (comparison.a, comparison.b) == ("old", "new")
    assert (
        comparison.only_in_a == ["s1"]
        and comparison.only_in_b == ["s7"]
        and comparison.frames_differ == ["s3"]
    )
    pairs = {p.sequence: p for p in comparison.pairs}
    assert sorted(pairs) == ["s2", "s4", "s5", "s6", "u1", "u2"]
    assert pairs["s2"].d_auc == pytest.approx(1.0) and pairs["u1"].d_dp == pytest.approx(30.0)
    assert [p.sequence for p in comparison.big_wins] == ["u1"]
    assert [p.sequence for p in comparison.big_losses] == ["u2"]
    assert pairs["u1"].group == "aerial" and pairs["s2"].group == "OTB-style"
    overall = comparison.subsets["all"]["auc"]
    assert overall.mean == pytest.approx((4 * 1.0 + 15.0 - 12.0) / 6)
    assert (overall.wins, overall.losses, overall.ties) == (5, 1, 0)
    assert set(comparison.subsets) == {"all", "half 1", "half 2", "OTB-style", "aerial"}
    assert comparison.subsets["aerial"]["auc"].sequences == 2


def test_selectors_must_name_one_tracker(tmp_path):
    _saved_run(tmp_path / "two", {"x": {"s": (0.5, 0.5, 10)}, "y": {"s": (0.5, 0.5, 10)}})
    with pytest.raises(SavedRunError, match="holds 2 trackers"):
        load_saved_run(str(tmp_path / "two"))
    with pytest.raises(SavedRunError, match="no tracker 'z'"):
        load_saved_run(f"{tmp_path / 'two'}:z")
    with pytest.raises(SavedRunError, match=r"no report\.json"):
        load_saved_run(str(tmp_path))
    assert load_saved_run(f"{tmp_path / 'two'}:y").tracker == "y"


def test_compare_command_line_on_saved_runs(tmp_path):
    names = [f"q{i:02d}" for i in range(12)]
    a = {n: (0.50, 0.60, 30) for n in names}
    b = {n: (0.50 + 0.01 * (i % 4), 0.60, 30) for i, n in enumerate(names)}  # +0..+3 points
    _saved_run(tmp_path / "runs", {"a": a, "b": b})
    done = run_cli(
        "compare", f"{tmp_path / 'runs'}:a", f"{tmp_path / 'runs'}:b", "--json", str(tmp_path / "c.json")
    )
    assert done.returncode == 0, done.stderr
    assert "**Verdict: adopt**" in done.stdout and "| all | 12 | +1.50 |" in done.stdout
    report = json.loads((tmp_path / "c.json").read_text())
    assert report["verdict"] == "adopt" and report["compared"] == 12
    assert report["subsets"]["all"]["auc"]["mean"] == pytest.approx(1.5)
    low, high = report["subsets"]["all"]["auc"]["interval"]
    assert 0 < low < 1.5 < high < 3
    assert report["bootstrap"] == {"resamples": 10000, "seed": 20269, "confidence": 0.9, "kind": "percentile"}
    assert {s["half"] for s in report["sequences"]} == {1, 2}

    done = run_cli("compare", str(tmp_path / "runs"), f"{tmp_path / 'runs'}:b")
    assert done.returncode == 2 and "pick one as" in done.stderr


@needs_shared_data
def test_compare_on_a_real_run(tmp_path_factory, tmp_path):
    run = harness_run(tmp_path_factory)
    done = run_cli("compare", f"{run}:cv-KCF", f"{run}:baseline", "--json", str(tmp_path / "c.json"))
    assert done.returncode == 0, done.stderr
    report = json.loads((run / "report.json").read_text())["trackers"]
    compared = json.loads((tmp_path / "c.json").read_text())
    assert compared["compared"] == 3 and compared["missing_from_a"] == [] == compared["missing_from_b"]
    for row in compared["sequences"]:
        expected = (
            report["baseline"]["sequences"][row["sequence"]]["auc"]
            - report["cv-KCF"]["sequences"][row["sequence"]]["auc"]
        )
        assert row["d_auc"] == pytest.approx(100 * expected)
        assert row["group"] == "OTB-style"
    assert "B = baseline against A = cv-KCF" in done.stdout
