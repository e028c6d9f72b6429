"""``run --perturb N``: N passes per sequence from shifted first boxes, and what compare and diverge
make of such runs. Everything runs on small synthetic clips (no shared data needed)."""

from __future__ import annotations

import json
import re
import shutil

import numpy as np
import pytest
from eval_support import moving_square_sequence, run_cli

from core.eval import otb
from core.eval.cli import parse_args
from core.eval.metrics import evaluate_boxes
from core.eval.perturb import MAX_PASSES, OFFSETS, offsets, result_name, shifted
from core.eval.specs import OURS, PEER, TrackerSpec

TRACKERS = ("baseline", "cv-KCF")
CLIPS = {"Drift": (12, 2), "Fast": (10, 3), "Slow": (14, 1)}  # name -> (frames, pixels per frame)
PASSES = 3
TIMING_KEYS = {"seconds", "fps", "cpu_seconds", "cpu_fps", "fps_median", "fps_total", "cpu_fps_median"}
TIMING_KEYS |= {"cpu_fps_total", "started_utc", "finished_utc", "machine", "command", "jobs", "timing_valid"}


def _without_timings(value):
    """report.json without what differs from run to run (clocks, machine, command, jobs)."""
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if k not in TIMING_KEYS}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


def _make_clips(root) -> dict[str, np.ndarray]:
    return {
        name: moving_square_sequence(root, name, frames=frames, step=step)
        for name, (frames, step) in CLIPS.items()
    }


def _run(sequences, out, *extra: str):
    done = run_cli(
        "--sequences", str(sequences), "--preset", "baseline", "--peer", "cv-KCF", *extra, "--out", str(out)
    )
    assert done.returncode == 0, done.stderr
    return done


def _report(folder) -> dict:
    return json.loads((folder / "report.json").read_text())


# ---------------------------------------------------------------- the offsets


def test_the_offsets_are_fixed_and_a_run_uses_the_first_n(capsys):
    assert OFFSETS == ((0, 0), (1, 1), (-1, -1), (1, -1), (-1, 1), (2, 0), (0, 2), (-2, 0), (0, -2))
    assert len(set(OFFSETS)) == MAX_PASSES
    assert offsets(3) == [(0, 0), (1, 1), (-1, -1)] and offsets(1) == [(0, 0)]
    for bad in (0, MAX_PASSES + 1):
        with pytest.raises(ValueError, match="1 to 9"):
            offsets(bad)
    assert shifted((10.5, 20.0, 30.0, 40.0), 0) == (10.5, 20.0, 30.0, 40.0)
    assert shifted((10.5, 20.0, 30.0, 40.0), 2) == (9.5, 19.0, 30.0, 40.0)  # size unchanged
    assert (result_name("Girl", 0), result_name("Girl", 4)) == ("Girl.txt", "Girl.pass4.txt")
    assert parse_args(["--sequences", "S", "--peer", "cv-KCF", "--out", "O"]).perturb == 1
    for argv in (["--perturb", "0"], ["--perturb", str(MAX_PASSES + 1)]):
        with pytest.raises(SystemExit) as exit_info:
            parse_args(["--sequences", "S", "--peer", "cv-KCF", "--out", "O", *argv])
        assert exit_info.value.code == 2 and "--perturb must be 1 to 9" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parse_args(["diverge", "A", "B", "--pass", "-1"])
    assert "--pass must be at least 0" in capsys.readouterr().err


# ---------------------------------------------------------------- N = 1: what the harness always did


def _direct_boxes(tracker: str, sequence: otb.Sequence) -> np.ndarray:
    """The tracker driven by hand from the first ground-truth box, without the harness's runner."""
    spec = (
        TrackerSpec(OURS, tracker, {"preset": tracker})
        if tracker == "baseline"
        else TrackerSpec(PEER, tracker)
    )
    frames = otb.decode_frames(sequence)
    instance = spec.build()
    boxes = [instance.init(frames[0], sequence.init_box).box]
    boxes += [instance.update(frame).box for frame in frames[1:]]
    return otb.to_one_based(np.asarray(boxes, dtype=np.float64))


# The report's layout before --perturb existed: with one pass it must stay exactly this.
PLAIN_REPORT_KEYS = ["report_version", "started_utc", "finished_utc", "command", "sequences_dir", "manifest",
                     "max_frames", "jobs", "timing_valid", "protocol", "machine", "trackers"]  # fmt: skip
PLAIN_TRACKER_KEYS = ["overall", "fps_median", "fps_total", "cpu_fps_median", "cpu_fps_total", "frames",
                      "seconds", "attributes", "sequences"]  # fmt: skip
PLAIN_SEQUENCE_KEYS = ["dataset", "dp", "auc", "op", "sequences", "precision_curve", "success_curve", "frames",
                       "seconds", "fps", "cpu_seconds", "cpu_fps", "states", "state_vs_iou"]  # fmt: skip
PLAIN_SECTIONS = [
    "# OTB one-pass evaluation",
    "## What the state means",
    "## Per attribute",
    "## Per sequence",
]


def test_one_pass_writes_exactly_what_a_plain_run_wrote(tmp_path):
    groundtruth = _make_clips(tmp_path / "seq")
    _run(tmp_path / "seq", tmp_path / "plain")
    _run(tmp_path / "seq", tmp_path / "one", "--perturb", "1")

    for folder in ("plain", "one"):
        report = _report(tmp_path / folder)
        assert list(report) == PLAIN_REPORT_KEYS
        for tracker in TRACKERS:
            assert sorted(p.name for p in (tmp_path / folder / tracker).iterdir()) == [
                f"{name}.txt" for name in sorted(CLIPS)
            ]  # no .pass<k> files
            record = report["trackers"][tracker]
            described = ["kind", "requested", "config"] if tracker == "baseline" else ["kind", "config"]
            assert list(record) == described + PLAIN_TRACKER_KEYS
            for name in CLIPS:
                sequence = otb.load_sequence(tmp_path / "seq", name)
                expected = tmp_path / "expected" / tracker / f"{name}.txt"
                otb.write_results(expected, _direct_boxes(tracker, sequence))
                written = (tmp_path / folder / tracker / f"{name}.txt").read_bytes()
                assert written == expected.read_bytes(), (folder, tracker, name)
                scores = evaluate_boxes(otb.read_boxes(expected), groundtruth[name])
                assert list(record["sequences"][name]) == PLAIN_SEQUENCE_KEYS
                assert record["sequences"][name]["success_curve"] == scores.success.tolist()
                assert record["sequences"][name]["auc"] == scores.auc
        summary = (tmp_path / folder / "summary.md").read_text()
        assert [line for line in summary.splitlines() if line.startswith("#")] == PLAIN_SECTIONS
        assert "Perturbed" not in summary and "min–max" not in summary
    assert _without_timings(_report(tmp_path / "plain")) == _without_timings(_report(tmp_path / "one"))


# ---------------------------------------------------------------- N = 3


@pytest.fixture(scope="module")
def perturbed(tmp_path_factory):
    """The clips run with --perturb 3, once with --jobs 1 and once with --jobs 2, and a plain run
    of copies of the clips whose first ground-truth row is shifted by each pass's offset: the
    three separate runs that pass k must reproduce."""
    root = tmp_path_factory.mktemp("perturb")
    groundtruth = _make_clips(root / "seq")
    for name in CLIPS:
        for k in range(PASSES):
            shutil.copytree(root / "seq" / name, root / "shifted" / f"{name}_{k}")
            moved = groundtruth[name].copy()
            moved[0, :2] += OFFSETS[k]
            otb.write_results(root / "shifted" / f"{name}_{k}" / otb.GROUNDTRUTH_FILE, moved)
    serial = _run(root / "seq", root / "j1", "--perturb", str(PASSES))
    parallel = _run(root / "seq", root / "j2", "--perturb", str(PASSES), "--jobs", "2")
    _run(root / "shifted", root / "separate")
    return {"root": root, "groundtruth": groundtruth, "stderr": (serial.stderr, parallel.stderr)}


def test_three_passes_score_the_mean_of_three_runs_from_the_shifted_boxes(perturbed):
    root, groundtruth = perturbed["root"], perturbed["groundtruth"]
    report = _report(root / "j1")
    assert report["perturb"]["passes"] == PASSES
    assert report["perturb"]["offsets"] == [[0, 0], [1, 1], [-1, -1]]
    assert report["timing_valid"] is True  # each pass timed as in a plain run
    for tracker in TRACKERS:
        record = report["trackers"][tracker]
        per_sequence_curves, spreads = [], []
        for name in CLIPS:
            truth = groundtruth[name]
            passes = []
            for k in range(PASSES):
                # pass k's boxes are those of a plain run started from the shifted box ...
                separate = (root / "separate" / tracker / f"{name}_{k}.txt").read_bytes()
                assert (root / "j1" / tracker / result_name(name, k)).read_bytes() == separate
                boxes = otb.read_boxes(root / "separate" / tracker / f"{name}_{k}.txt")
                assert boxes[0, 0] == truth[0, 0] + OFFSETS[k][0] and np.all(boxes[0, 2:] == truth[0, 2:])
                # ... scored against the true ground truth, not the shifted start
                passes.append(evaluate_boxes(boxes, truth))
            boxes = [otb.read_boxes(root / "j1" / tracker / result_name(name, k)) for k in range(PASSES)]
            assert not np.array_equal(boxes[0], boxes[1]) and not np.array_equal(boxes[1], boxes[2])

            sequence = record["sequences"][name]
            aucs = [s.auc for s in passes]
            assert sequence["auc"] == pytest.approx(np.mean(aucs), abs=1e-12)
            assert sequence["dp"] == pytest.approx(np.mean([s.dp for s in passes]), abs=1e-12)
            np.testing.assert_allclose(
                sequence["success_curve"], np.mean([s.success for s in passes], axis=0)
            )
            np.testing.assert_allclose(
                sequence["precision_curve"], np.mean([s.precision for s in passes], axis=0)
            )
            assert [p["auc"] for p in sequence["passes"]] == aucs
            assert [p["dp"] for p in sequence["passes"]] == [s.dp for s in passes]
            assert [p["offset"] for p in sequence["passes"]] == [[0, 0], [1, 1], [-1, -1]]
            assert sequence["auc_spread"] == pytest.approx(max(aucs) - min(aucs))
            # timings: every pass timed, the sequence's FPS over all of them
            assert sequence["frames"] == CLIPS[name][0]
            assert sequence["seconds"] == pytest.approx(sum(p["seconds"] for p in sequence["passes"]))
            assert sequence["fps"] == pytest.approx(PASSES * CLIPS[name][0] / sequence["seconds"])
            assert sum(sequence["states"].values()) == PASSES * (CLIPS[name][0] - 1)
            per_sequence_curves.append(np.mean([s.success for s in passes], axis=0))
            spreads.append(max(aucs) - min(aucs))
        # overall: each sequence weighs the same, as with one pass
        assert record["overall"]["auc"] == pytest.approx(np.mean(per_sequence_curves), abs=1e-12)
        assert record["frames"] == PASSES * sum(frames for frames, _ in CLIPS.values())
        assert record["perturb_spread"]["auc_spread_mean"] == pytest.approx(np.mean(spreads))

    summary = (root / "j1" / "summary.md").read_text()
    assert "mean over 3 passes per sequence" in summary.split("\n\n| tracker |")[0]  # above the table
    section = summary.split("## Perturbed starts: 3 passes per sequence")[1].split("## What the state")[0]
    assert "(0, 0), (+1, +1), (−1, −1)" in section
    for tracker in TRACKERS:
        spread = 100 * report["trackers"][tracker]["perturb_spread"]["auc_spread_mean"]
        assert re.search(rf"^\| {re.escape(tracker)} \| {spread:.1f} \| ", section, re.MULTILINE), tracker
    assert "AUC (min–max) / DP / FPS" in summary


def test_jobs_2_gives_the_passes_of_jobs_1_and_the_bar_counts_every_pass(perturbed):
    root = perturbed["root"]
    for tracker in TRACKERS:
        files = sorted(p.name for p in (root / "j1" / tracker).iterdir())
        assert len(files) == PASSES * len(CLIPS)
        assert files == sorted(p.name for p in (root / "j2" / tracker).iterdir())
        for file in files:
            assert (root / "j1" / tracker / file).read_bytes() == (root / "j2" / tracker / file).read_bytes()
    assert _without_timings(_report(root / "j1")) == _without_timings(_report(root / "j2"))
    total = PASSES * len(TRACKERS) * sum(frames for frames, _ in CLIPS.values())
    for stderr in perturbed["stderr"]:
        assert f"{total}/{total}" in stderr


# ---------------------------------------------------------------- compare


def test_compare_pairs_the_averaged_scores_and_says_the_bootstrap_is_over_sequences(perturbed, tmp_path):
    root = perturbed["root"]
    done = run_cli(
        "compare", f"{root / 'j1'}:cv-KCF", f"{root / 'j1'}:baseline", "--json", str(tmp_path / "c.json")
    )
    assert done.returncode == 0, done.stderr
    assert "bootstrap resamples sequences, not passes" in done.stdout
    assert "not independent samples" in done.stdout
    compared = json.loads((tmp_path / "c.json").read_text())
    assert compared["passes"] == PASSES and compared["compared"] == len(CLIPS)
    trackers = _report(root / "j1")["trackers"]
    for row in compared["sequences"]:
        averaged = {t: trackers[t]["sequences"][row["sequence"]]["auc"] for t in TRACKERS}
        assert row["d_auc"] == pytest.approx(100 * (averaged["baseline"] - averaged["cv-KCF"]))
    assert compared["subsets"]["all"]["auc"]["sequences"] == len(CLIPS)  # sequences, not passes
    # the paired numbers are the passes' means, which here are not pass 0's own
    baseline = trackers["baseline"]["sequences"]
    assert any(baseline[name]["auc"] != baseline[name]["passes"][0]["auc"] for name in CLIPS)


def _edited_copy(source, target, edit):
    shutil.copytree(source, target)
    report = _report(target)
    edit(report)
    (target / "report.json").write_text(json.dumps(report))
    return target


def test_compare_refuses_runs_with_other_passes(perturbed, tmp_path):
    root = perturbed["root"]
    # The same folder read as a plain run (no "perturb" in its report): without the check, compare
    # would pair it with the perturbed run and succeed.
    plain = _edited_copy(root / "j1", tmp_path / "plain", lambda report: report.pop("perturb"))
    assert run_cli("compare", f"{plain}:cv-KCF", f"{plain}:baseline").returncode == 0
    done = run_cli("compare", f"{plain}:baseline", f"{root / 'j1'}:baseline")
    assert done.returncode == 2 and done.stdout == ""
    assert "cannot pair these runs" in done.stderr
    assert "made one pass per sequence" in done.stderr and "made 3 passes per sequence" in done.stderr

    # The same number of passes from other offsets (a run made after OFFSETS changed) is refused too.
    def other_third_offset(report: dict) -> None:
        report["perturb"]["offsets"][2] = [2, 0]

    edited = _edited_copy(root / "j1", tmp_path / "edited", other_third_offset)
    done = run_cli("compare", f"{edited}:baseline", f"{root / 'j1'}:baseline")
    assert done.returncode == 2 and "(+2, 0)" in done.stderr and "cannot pair these runs" in done.stderr


# ---------------------------------------------------------------- diverge --pass


def test_diverge_reads_the_pass_it_is_given(tmp_path):
    # A run folder as `run --perturb 2` writes it, with boxes made by hand: "keeper" follows the
    # ground truth in both passes; "loser" does too in pass 0 but loses the target at frame 6 of
    # pass 1.
    groundtruth = moving_square_sequence(tmp_path / "seq", "Square", frames=16)
    lost = groundtruth.copy()
    lost[5:, 0] += 60
    run = tmp_path / "run"
    for tracker, passes in (("keeper", [groundtruth, groundtruth]), ("loser", [groundtruth, lost])):
        for k, boxes in enumerate(passes):
            otb.write_results(run / tracker / result_name("Square", k), boxes)
    record = {"auc": 0.5, "dp": 0.5, "frames": 16, "dataset": None}
    report = {
        "report_version": 2,
        "sequences_dir": str(tmp_path / "seq"),
        "perturb": {"passes": 2, "offsets": [[0, 0], [1, 1]]},
        "trackers": {t: {"sequences": {"Square": record}} for t in ("keeper", "loser")},
    }
    (run / "report.json").write_text(json.dumps(report))

    default = run_cli("diverge", f"{run}:keeper", f"{run}:loser", "--json", str(tmp_path / "d0.json"))
    assert default.returncode == 0, default.stderr
    assert "pass 0 (first box shifted by (0, 0) px)" in default.stdout
    assert json.loads((tmp_path / "d0.json").read_text())["events"] == []

    images = tmp_path / "strips"
    second = run_cli(
        "diverge", f"{run}:keeper", f"{run}:loser", "--pass", "1", "--json", str(tmp_path / "d1.json"),
        "--images", str(images),
    )  # fmt: skip
    assert second.returncode == 0, second.stderr
    assert "pass 1 (first box shifted by (+1, +1) px)" in second.stdout
    found = json.loads((tmp_path / "d1.json").read_text())
    assert found["pass"] == 1 and found["offset"] == [1, 1]
    assert [(e["lost_by"], e["frame"]) for e in found["events"]] == [("loser", 6)]
    assert [p.name for p in images.iterdir()] == ["Square_pass1_frame00006_loser-lost.png"]

    beyond = run_cli("diverge", f"{run}:keeper", f"{run}:loser", "--pass", "2")
    assert beyond.returncode == 2 and "--pass 2" in beyond.stderr and "made 2 passes" in beyond.stderr
