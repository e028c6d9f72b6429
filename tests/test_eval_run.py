"""``python -m core.eval [run]``: sub-commands, --variant, --jobs and ground truth with NaN rows."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest
from eval_support import SEQUENCES, moving_square_sequence, needs_shared_data, run_cli

from core.eval import otb
from core.eval.cli import build_parser, parse_args
from core.eval.metrics import evaluate_boxes
from core.eval.specs import OURS, PEER, SpecError, parse_variant, specs_from_args

# ---------------------------------------------------------------- command line


def test_bare_invocation_is_the_run_command():
    options = ["--sequences", "S", "--peer", "cv-KCF", "--out", "O", "--jobs", "2"]
    bare, explicit = parse_args(options), parse_args(["run", *options])
    assert bare == explicit
    assert bare.command == "run" and bare.jobs == 2 and bare.peer == ["cv-KCF"] and bare.variant == []
    help_text = build_parser().format_help()
    for command in ("run", "compare", "diverge", "speed"):
        assert command in help_text


def test_command_line_errors(capsys):
    for argv, message in [
        ([], "give a command"),
        (["--sequences", "S", "--out", "O"], "nothing to evaluate"),
        (["--sequences", "S", "--peer", "cv-KCF", "--out", "O", "--jobs", "0"], "--jobs must be at least 1"),
        (["speed", "--sequences", "S"], "at least one --preset or --variant"),
        (["compare", "only-one"], "required: B"),
    ]:
        with pytest.raises(SystemExit) as exit_info:
            parse_args(argv)
        assert exit_info.value.code == 2
        assert message in capsys.readouterr().err


def test_speed_defaults_to_csrt_as_its_peer():
    args = parse_args(["speed", "--sequences", "S", "--preset", "full"])
    assert args.peer == ["cv-CSRT"] and args.preset == ["full"]
    assert parse_args(["speed", "--sequences", "S", "--preset", "full", "--peer", "cv-KCF"]).peer == [
        "cv-KCF"
    ]


# ---------------------------------------------------------------- variants


def test_parse_variant():
    assert parse_variant('full-k0={"preset": "full", "kappa": 0}') == (
        "full-k0",
        {"preset": "full", "kappa": 0},
    )
    assert parse_variant("x={}") == ("x", {})  # TrackerConfig's own defaults
    for text, message in [
        ("no-equals-sign", "expected NAME=JSON"),
        ('={"preset": "full"}', "expected NAME=JSON"),
        ('a/b={"preset": "full"}', "letters, digits"),
        ('k={"preset": "full", kappa: 0}', "not valid JSON"),
        ('k=["full"]', "must be an object"),
    ]:
        with pytest.raises(SpecError, match=re.escape(message)):
            parse_variant(text)


def test_variant_configs_are_validated_and_names_must_differ():
    specs = specs_from_args(["baseline"], ['k0={"preset": "full", "kappa": 0}'], ["cv-KCF"])
    assert [(s.kind, s.name, s.config) for s in specs] == [
        (OURS, "baseline", {"preset": "baseline"}),
        (OURS, "k0", {"preset": "full", "kappa": 0}),
        (PEER, "cv-KCF", {}),
    ]
    with pytest.raises(SpecError, match=r"--variant bad: rejected by TrackerConfig: kappa: .* \(got -1\)"):
        specs_from_args([], ['bad={"preset": "full", "kappa": -1}'], [])
    with pytest.raises(SpecError, match=r"--variant typo: rejected by TrackerConfig.*kapa"):
        specs_from_args([], ['typo={"kapa": 0}'], [])
    with pytest.raises(SpecError, match="--preset nope"):
        specs_from_args(["nope"], [], [])
    with pytest.raises(SpecError, match="names collide: full"):
        specs_from_args(["full"], ['full={"preset": "full", "kappa": 0}'], [])
    with pytest.raises(SpecError, match="unknown --peer"):
        specs_from_args([], [], ["cv-MOSSE"])


def test_a_bad_variant_stops_before_any_frame_is_decoded(tmp_path):
    # The only frame of this sequence is not an image: had the harness started decoding, it would
    # fail with "cannot decode" instead of naming the variant.
    (tmp_path / "Broken" / "img").mkdir(parents=True)
    (tmp_path / "Broken" / "img" / "0001.jpg").write_bytes(b"not a jpeg")
    (tmp_path / "Broken" / otb.GROUNDTRUTH_FILE).write_text("1,1,10,10\n")
    for variant, message in [
        ('k={"preset": "full", "kappa": -1}', "--variant k: rejected by TrackerConfig"),
        ("k={preset: full}", "--variant k: not valid JSON"),
    ]:
        done = run_cli("--sequences", str(tmp_path), "--variant", variant, "--out", str(tmp_path / "o"))
        assert done.returncode == 2, done.stderr
        assert message in done.stderr and "decode" not in done.stderr
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- --jobs and the report


@needs_shared_data
def test_jobs_2_gives_the_results_of_jobs_1_and_flags_its_timings(tmp_path):
    variant = 's1={"preset": "baseline", "num_scales": 1}'
    common = ["--sequences", str(SEQUENCES), "--preset", "baseline", "--variant", variant, "--peer", "cv-KCF"]
    common += ["--sequence", "Couple", "--sequence", "Girl", "--sequence", "wakeboard7", "--max-frames", "20"]
    serial = run_cli(*common, "--out", str(tmp_path / "j1"))
    parallel = run_cli("run", *common, "--jobs", "2", "--out", str(tmp_path / "j2"))
    assert serial.returncode == 0, serial.stderr
    assert parallel.returncode == 0, parallel.stderr
    assert "180/180" in parallel.stderr  # the progress bar counts every frame of every tracker

    for tracker in ("baseline", "s1", "cv-KCF"):
        for sequence in ("Couple", "Girl", "wakeboard7"):
            one = (tmp_path / "j1" / tracker / f"{sequence}.txt").read_bytes()
            assert one == (tmp_path / "j2" / tracker / f"{sequence}.txt").read_bytes()
    reports = [json.loads((tmp_path / j / "report.json").read_text()) for j in ("j1", "j2")]
    timing_keys = {"seconds", "fps", "cpu_seconds", "cpu_fps"}
    for name, tracker in reports[0]["trackers"].items():
        other = reports[1]["trackers"][name]
        assert tracker["overall"] == other["overall"]
        for sequence, record in tracker["sequences"].items():
            same = {k: v for k, v in record.items() if k not in timing_keys}
            assert same == {k: v for k, v in other["sequences"][sequence].items() if k not in timing_keys}
    # Without a scale search the box keeps its size: the variant reached the tracker.
    fixed = otb.read_boxes(tmp_path / "j1" / "s1" / "Girl.txt")
    assert np.all(fixed[:, 2:] == fixed[0, 2:])
    assert not np.all(otb.read_boxes(tmp_path / "j1" / "baseline" / "Girl.txt")[:, 2:] == fixed[0, 2:])

    assert reports[0]["jobs"] == 1 and reports[0]["timing_valid"] is True
    assert reports[1]["jobs"] == 2 and reports[1]["timing_valid"] is False
    assert "Timings are not comparable" in (tmp_path / "j2" / "summary.md").read_text()
    assert "Timings are not comparable" not in (tmp_path / "j1" / "summary.md").read_text()

    from core import TrackerConfig

    trackers = reports[0]["trackers"]
    assert trackers["s1"]["kind"] == "ours" and trackers["s1"]["requested"] == json.loads(variant[3:])
    assert trackers["s1"]["config"] == TrackerConfig(preset="baseline", num_scales=1).model_dump(mode="json")
    assert trackers["baseline"]["config"] == TrackerConfig(preset="baseline").model_dump(mode="json")
    assert trackers["cv-KCF"]["kind"] == "peer"
    girl = trackers["baseline"]["sequences"]["Girl"]
    assert girl["dataset"] == "OTB-2015" and sum(girl["states"].values()) == 19  # one state per update
    assert trackers["baseline"]["sequences"]["wakeboard7"]["dataset"] == "UAV123@10fps"


def test_a_crash_in_a_worker_names_the_tracker_and_the_sequence(tmp_path):
    moving_square_sequence(tmp_path, "Steady", frames=6)
    moving_square_sequence(tmp_path, "Resized", frames=6)
    # One frame of another size: our tracker refuses it (FrameSizeMismatchError), a bug-level crash.
    frame = otb.decode_frames(otb.load_sequence(tmp_path, "Resized"))[3]
    import cv2

    cv2.imwrite(str(tmp_path / "Resized" / "img" / "0004.jpg"), cv2.resize(frame, (80, 60)))
    done = run_cli(
        "--sequences", str(tmp_path), "--preset", "baseline", "--jobs", "2", "--out", str(tmp_path / "o")
    )
    assert done.returncode == 1
    assert "baseline crashed on Resized: FrameSizeMismatchError" in done.stderr
    assert not (tmp_path / "o" / "report.json").exists()


# ---------------------------------------------------------------- NaN ground truth, end to end


def test_a_sequence_with_nan_rows_is_evaluated_and_a_nan_first_row_refused(tmp_path):
    groundtruth = moving_square_sequence(tmp_path / "ok", "Hidden", frames=12, nan_rows=(5, 6, 7))
    done = run_cli("--sequences", str(tmp_path / "ok"), "--peer", "cv-CSRT", "--out", str(tmp_path / "o"))
    assert done.returncode == 0, done.stderr
    boxes = otb.read_boxes(tmp_path / "o" / "cv-CSRT" / "Hidden.txt")
    record = json.loads((tmp_path / "o" / "report.json").read_text())["trackers"]["cv-CSRT"]["sequences"][
        "Hidden"
    ]
    assert record["frames"] == 12
    # The three NaN frames fail in success and pass in precision, exactly as OTB's invalid rows.
    expected = evaluate_boxes(boxes, np.nan_to_num(groundtruth, nan=0.0))
    np.testing.assert_allclose(record["success_curve"], expected.success)
    np.testing.assert_allclose(record["precision_curve"], expected.precision)
    assert record["success_curve"][0] <= 9 / 12 and record["precision_curve"][0] >= 3 / 12

    moving_square_sequence(tmp_path / "bad", "StartsHidden", frames=6, nan_rows=(0,))
    done = run_cli("--sequences", str(tmp_path / "bad"), "--peer", "cv-CSRT", "--out", str(tmp_path / "o2"))
    assert done.returncode == 2
    assert "StartsHidden: the first evaluated frame's ground truth is nan" in done.stderr
