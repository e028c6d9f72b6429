"""`astabscf-track` end to end: image folders and video files, in-process and through a real
service over REST and WebSocket, CSV/JSON boxes and the annotated video."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from client.cli import main

REPO = Path(__file__).resolve().parents[1]
N_FRAMES = 15
PRESET = "baseline"  # the fastest preset; the point here is the plumbing, not accuracy


@pytest.fixture(scope="module")
def frame_folder(tmp_path_factory, jpeg_sequence) -> Path:
    folder = tmp_path_factory.mktemp("frames")
    for i, jpeg in enumerate(jpeg_sequence.frames[:N_FRAMES]):
        (folder / f"{i + 1:04d}.jpg").write_bytes(jpeg)
    return folder


@pytest.fixture(scope="module")
def video_file(tmp_path_factory, jpeg_sequence) -> Path:
    import cv2
    import numpy as np

    path = tmp_path_factory.mktemp("video") / "clip.mp4"
    writer = cv2.VideoWriter(
        str(path), cv2.VideoWriter_fourcc(*"mp4v"), 25.0, (jpeg_sequence.width, jpeg_sequence.height)
    )
    for jpeg in jpeg_sequence.frames[:N_FRAMES]:
        writer.write(cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
    writer.release()
    return path


def _box_arg(jpeg_sequence) -> str:
    return ",".join(f"{v:.2f}" for v in jpeg_sequence.first_box)


def _read_csv(path: Path) -> list[dict]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def _boxes(rows) -> list[float]:
    return [float(r[k]) for r in rows for k in ("x", "y", "w", "h")]


@pytest.fixture(scope="module")
def local_rows(frame_folder, jpeg_sequence, tmp_path_factory) -> list[dict]:
    out = tmp_path_factory.mktemp("local") / "boxes.csv"
    assert (
        main(
            [
                str(frame_folder),
                "--box",
                _box_arg(jpeg_sequence),
                "--local",
                "--preset",
                PRESET,
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    return _read_csv(out)


def test_local_run_writes_one_row_per_frame(local_rows, jpeg_sequence):
    assert [int(r["frame"]) for r in local_rows] == list(range(N_FRAMES))
    assert local_rows[0]["state"] == "initialized"
    assert _boxes(local_rows[:1]) == pytest.approx(list(jpeg_sequence.first_box), abs=0.01)
    assert {r["state"] for r in local_rows[1:]} <= {"tracking", "uncertain", "lost"}
    assert all(0.0 <= float(r["confidence"]) <= 1.0 for r in local_rows)
    # the object moves in this clip and the box follows it somewhere
    assert _boxes(local_rows[-1:]) != pytest.approx(_boxes(local_rows[:1]), abs=0.5)


def test_server_rest_gives_the_same_boxes_as_local(
    service_url, frame_folder, jpeg_sequence, local_rows, tmp_path
):
    out = tmp_path / "boxes.csv"
    assert (
        main(
            [
                str(frame_folder),
                "--box",
                _box_arg(jpeg_sequence),
                "--server",
                service_url,
                "--preset",
                PRESET,
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    rows = _read_csv(out)
    assert len(rows) == N_FRAMES
    assert _boxes(rows) == pytest.approx(_boxes(local_rows), abs=0.011)  # CSV keeps 2 decimals
    assert [r["state"] for r in rows] == [r["state"] for r in local_rows]


def test_server_websocket_json_output_and_annotated_video(service_url, video_file, jpeg_sequence, tmp_path):
    import cv2

    out = tmp_path / "boxes.json"
    annotated = tmp_path / "annotated.mp4"
    assert (
        main(
            [
                str(video_file),
                "--box",
                _box_arg(jpeg_sequence),
                "--server",
                service_url,
                "--ws",
                "--preset",
                PRESET,
                "--out",
                str(out),
                "--video-out",
                str(annotated),
                "--no-progress",
            ]
        )
        == 0
    )
    report = json.loads(out.read_text())
    assert report["frames_tracked"] == N_FRAMES and report["backend"].startswith("websocket")
    assert [f["frame"] for f in report["frames"]] == list(range(N_FRAMES))
    assert report["frames"][0]["state"] == "initialized"
    capture = cv2.VideoCapture(str(annotated))
    frames = 0
    while capture.read()[0]:
        frames += 1
    assert frames == N_FRAMES
    assert int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)) == jpeg_sequence.width


def test_video_and_folder_sources_agree_locally(video_file, jpeg_sequence, tmp_path):
    """The video path decodes every frame: same count, boxes stay in the image."""
    out = tmp_path / "boxes.csv"
    assert (
        main(
            [
                str(video_file),
                "--box",
                _box_arg(jpeg_sequence),
                "--local",
                "--preset",
                PRESET,
                "--max-frames",
                "6",
                "--out",
                str(out),
                "--no-progress",
            ]
        )
        == 0
    )
    rows = _read_csv(out)
    assert len(rows) == 6
    assert all(-float(r["w"]) < float(r["x"]) < jpeg_sequence.width for r in rows)


def test_command_line_errors_exit_non_zero(frame_folder, tmp_path, capsys):
    with pytest.raises(SystemExit) as bad_box:
        main([str(frame_folder), "--box", "1,2,3"])
    assert bad_box.value.code == 2
    with pytest.raises(SystemExit) as bad_count:
        main([str(frame_folder), "--box", "1,2,3,4", "--max-frames", "-1"])
    assert bad_count.value.code == 2
    # checked before any frame is tracked, each with a message that names the option
    assert main([str(frame_folder), "--box", "1,2,3,4", "--local", "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err
    assert main([str(frame_folder), "--box", "1,2,3,4", "--local", "--ws"]) == 2
    assert "--ws" in capsys.readouterr().err
    assert main([str(frame_folder), "--box", "1,2,3,4", "--local", "--config", "notjson"]) == 2
    assert "--config is not JSON" in capsys.readouterr().err
    assert main([str(tmp_path / "missing.avi"), "--box", "1,2,3,4", "--local"]) == 2
    assert (
        main([str(frame_folder), "--box", "10,10,20,20", "--server", "http://127.0.0.1:9", "--no-progress"])
        == 2
    )


def test_module_entry_point_and_console_script(frame_folder, jpeg_sequence):
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["astabscf-track"] == "client.cli:main"
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "client.cli",
            str(frame_folder),
            "--box",
            _box_arg(jpeg_sequence),
            "--local",
            "--preset",
            PRESET,
            "--max-frames",
            "3",
            "--no-progress",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    lines = done.stdout.strip().splitlines()
    assert lines[0] == "frame,x,y,w,h,confidence,state" and len(lines) == 4


def test_several_boxes_one_row_per_target_per_frame_local_and_server(
    service_url, frame_folder, jpeg_sequence, local_rows, tmp_path
):
    """Two --box with labels: one row per target per frame (target, label columns), the same
    boxes in-process and through the service (REST and --ws), the first target equal to a
    one-box run, and an annotated video with both boxes."""
    second = "100,90,40,40"
    common = ["--box", _box_arg(jpeg_sequence), "--label", "walker", "--box", second, "--label", "tree"]
    runs = {}
    for where in (["--local"], ["--server", service_url], ["--server", service_url, "--ws"]):
        out = tmp_path / f"{'-'.join(w.strip('-') for w in where[::2])}.csv"
        args = [str(frame_folder), *common, *where, "--preset", PRESET, "--out", str(out), "--no-progress"]
        if where == ["--local"]:
            args += ["--video-out", str(tmp_path / "multi.mp4")]
        assert main(args) == 0
        runs[" ".join(where[::2])] = _read_csv(out)
    local, served, streamed = runs["--local"], runs["--server"], runs["--server --ws"]
    assert list(local[0]) == ["frame", "target", "label", "x", "y", "w", "h", "confidence", "state"]
    assert [(int(r["frame"]), r["target"], r["label"]) for r in local] == [
        (i, t, label) for i in range(N_FRAMES) for t, label in (("t0", "walker"), ("t1", "tree"))
    ]
    assert _boxes(served) == pytest.approx(_boxes(local), abs=0.011)
    assert [(r["frame"], r["target"], r["label"]) for r in streamed] == [
        (r["frame"], r["target"], r["label"]) for r in local
    ]
    assert _boxes(streamed) == pytest.approx(_boxes(local), abs=0.011)
    assert _boxes([r for r in local if r["target"] == "t0"]) == pytest.approx(_boxes(local_rows), abs=0.011)
    import cv2

    video = cv2.VideoCapture(str(tmp_path / "multi.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == N_FRAMES
    video.release()


def test_a_run_stopped_by_a_bad_frame_keeps_the_frames_before_it(
    service_url, jpeg_sequence, tmp_path, capsys
):
    """A frame the server refuses (here one of another size) ends the run with exit 2 and a
    message naming that frame and its file; the frames tracked before it are written to --out,
    marked incomplete. Before, one failure threw every result away."""
    import cv2
    import numpy as np

    folder = tmp_path / "mixed"
    folder.mkdir()
    for i, jpeg in enumerate(jpeg_sequence.frames[:3]):
        (folder / f"{i + 1:04d}.jpg").write_bytes(jpeg)
    other = cv2.imencode(".jpg", np.full((120, 160, 3), 90, np.uint8))[1].tobytes()
    (folder / "0004.jpg").write_bytes(other)
    (folder / "0005.jpg").write_bytes(jpeg_sequence.frames[3])
    out = tmp_path / "boxes.json"
    args = [str(folder), "--box", _box_arg(jpeg_sequence), "--server", service_url, "--preset", PRESET]
    assert main([*args, "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "frame 3 (0004.jpg)" in err and "frame_size_mismatch" in err and str(out) in err
    saved = json.loads(out.read_text())
    assert saved["complete"] is False and saved["stopped_at_frame"] == 3
    assert [f["frame"] for f in saved["frames"]] == [0, 1, 2]


def test_one_labelled_box_keeps_its_label_in_the_output(local_rows, frame_folder, jpeg_sequence, tmp_path):
    out = tmp_path / "labelled.csv"
    args = [str(frame_folder), "--box", _box_arg(jpeg_sequence), "--label", "person", "--local"]
    assert main([*args, "--preset", PRESET, "--max-frames", "3", "--out", str(out), "--no-progress"]) == 0
    rows = _read_csv(out)
    assert [r["label"] for r in rows] == ["person"] * 3 and [r["target"] for r in rows] == ["t0"] * 3
    assert _boxes(rows) == _boxes(local_rows[:3])


def test_a_missing_api_key_says_how_to_give_one(service_factory, frame_folder, jpeg_sequence, capsys):
    url = service_factory({"TRACKER_REDIS_URL": "", "TRACKER_API_KEYS": "key-one"}).url
    args = [str(frame_folder), "--box", _box_arg(jpeg_sequence), "--server", url, "--no-progress"]
    assert main([*args, "--max-frames", "2"]) == 2
    err = capsys.readouterr().err
    assert "401 unauthenticated" in err and "--api-key" in err
    assert main([*args, "--max-frames", "2", "--api-key", "key-one", "--preset", PRESET]) == 0
