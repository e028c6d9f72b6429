"""`astabscf-track`: track objects through a video file or an image folder, from first boxes.

    astabscf-track bag.avi --box 300,120,80,110 --out boxes.csv --video-out annotated.mp4
    astabscf-track sequences/Basketball --box 197,213,34,81 --local --preset full
    astabscf-track street.mp4 --box 10,20,40,80 --label person --box 200,90,60,40 --label car

Several `--box` track several targets (one session on the service): one row per target per
frame, with `target` and `label` columns, and each box in its own colour in `--video-out`.

By default the frames go to a running service (REST, or `--ws` for one lossless WebSocket
stream); `--local` runs the tracker in this process instead, without any server.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
import time
from pathlib import Path
from typing import Any, Protocol

from .errors import TrackerClientError
from .frames import Frame, FrameSource
from .images import encode_array
from .retry import NO_RETRY, RetryNotice, RetryPolicy

DEFAULT_SERVER = os.environ.get("ASTABSCF_SERVER", "http://127.0.0.1:8000")


class Backend(Protocol):
    """Tracks the targets of one stream: `init` with every first box, then `update`; each
    returns one row per target, in the order of the boxes."""

    name: str

    def init(self, frame: Frame, boxes: list[tuple[float, ...]], labels: list[str | None]) -> list[dict]: ...
    def update(self, frame: Frame) -> list[dict[str, Any]]: ...
    def close(self) -> None: ...


class RunStopped(RuntimeError):
    """A run that stopped before its last frame; says at which frame, and where the frames
    tracked before it were saved."""


def _row(index: int, box, confidence: float, state: str, target: str = "t0", label=None) -> dict[str, Any]:
    x, y, w, h = (float(v) for v in box)
    return {
        "frame": index,
        "target": target,
        "label": label or "",
        "x": x,
        "y": y,
        "w": w,
        "h": h,
        "confidence": float(confidence),
        "state": state,
    }


def _rows(index: int, result) -> list[dict[str, Any]]:
    """One row per target of a client `FrameResult`."""
    return [_row(index, t.box, t.confidence, t.state, t.target_id, t.label) for t in result.targets]


class LocalBackend:
    """core.Tracker in this process, one per target."""

    def __init__(self, config: dict[str, Any]):
        self.name = "local"
        self.config = config
        self.trackers: list = []
        self.labels: list[str | None] = []

    @staticmethod
    def _as_row(index: int, i: int, label, result) -> dict[str, Any]:
        data = result.to_dict()
        b = data["box"]
        return _row(
            index, (b["x"], b["y"], b["w"], b["h"]), data["confidence"], data["state"], f"t{i}", label
        )

    def init(self, frame: Frame, boxes, labels) -> list[dict[str, Any]]:
        from core import Tracker, TrackerConfig

        self.trackers = [Tracker(TrackerConfig(**self.config)) for _ in boxes]
        self.labels = list(labels)
        return [
            self._as_row(frame.index, i, label, t.init(frame.image, tuple(box)))
            for i, (t, box, label) in enumerate(zip(self.trackers, boxes, labels))
        ]

    def update(self, frame: Frame) -> list[dict[str, Any]]:
        return [
            self._as_row(frame.index, i, label, t.update(frame.image))
            for i, (t, label) in enumerate(zip(self.trackers, self.labels))
        ]

    def close(self) -> None:
        pass


def _jpeg(frame: Frame) -> bytes:
    return frame.jpeg if frame.jpeg is not None else encode_array(frame.image)


def _create_targets(boxes, labels) -> dict[str, Any]:
    """The clients' keyword arguments for the --box / --label targets: one unlabelled box makes a
    v1 one-target session (`box`), anything else `boxes` with `labels`."""
    if len(boxes) == 1 and labels[0] is None:
        return {"box": tuple(boxes[0])}
    return {"box": None, "boxes": [tuple(b) for b in boxes], "labels": labels}


class RestBackend:
    """One session on a service over REST (one request per frame; re-created on 404/410)."""

    def __init__(self, server: str, api_key: str | None, config: dict[str, Any], retry: RetryPolicy):
        from .sync_client import TrackerClient

        self.name = f"rest {server}"
        self.config = config
        self.client = TrackerClient(server, api_key, retry=retry)

    def init(self, frame: Frame, boxes, labels) -> list[dict[str, Any]]:
        r = self.client.create_session(
            _jpeg(frame), config=self.config or None, **_create_targets(boxes, labels)
        )
        return _rows(frame.index, r)

    def update(self, frame: Frame) -> list[dict[str, Any]]:
        return _rows(frame.index, self.client.track(_jpeg(frame)))

    def close(self) -> None:
        """Best effort: the boxes are already saved, and a session not deleted expires by its
        TTL. One try, no retries, and a failure is a warning, never the run's error."""
        try:
            if self.client.session_id:
                self.client.retry = NO_RETRY
                self.client.delete()
        except TrackerClientError as exc:
            print(f"astabscf-track: warning: could not delete the session ({exc})", file=sys.stderr)
        finally:
            self.client.close()


class StreamBackend:
    """One lossless WebSocket stream: every frame is tracked, in order."""

    def __init__(self, server: str, api_key: str | None, config: dict[str, Any], retry: RetryPolicy):
        from .stream import TrackerStream

        self.name = f"websocket {server}"
        self.config = config
        self.stream = TrackerStream(server, api_key, mode="lossless", retry=retry)

    def init(self, frame: Frame, boxes, labels) -> list[dict[str, Any]]:
        r = self.stream.start(_jpeg(frame), config=self.config or None, **_create_targets(boxes, labels))
        return _rows(frame.index, r)

    def update(self, frame: Frame) -> list[dict[str, Any]]:
        return _rows(frame.index, self.stream.track(_jpeg(frame)))

    def close(self) -> None:
        self.stream.close()


def parse_box(text: str) -> tuple[float, float, float, float]:
    parts = [p for p in text.replace(" ", ",").split(",") if p]
    if len(parts) != 4:
        raise argparse.ArgumentTypeError("box must be x,y,w,h (four numbers, 0-based pixels)")
    try:
        x, y, w, h = (float(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"box must be numbers: {text!r}") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError("box width and height must be positive")
    return x, y, w, h


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a whole number: {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="astabscf-track",
        description="Track objects through a video or an image folder, starting from first boxes.",
    )
    parser.add_argument("source", help="video file, or a folder of images (name order; OTB SEQ/img works)")
    parser.add_argument(
        "--box",
        required=True,
        type=parse_box,
        action="append",
        help="first-frame box x,y,w,h in 0-based pixels; once per target",
    )
    parser.add_argument(
        "--label", action="append", default=None, help="a target's label, in the order of the --box options"
    )
    where = parser.add_mutually_exclusive_group()
    where.add_argument(
        "--server", default=None, help=f"service base URL (default $ASTABSCF_SERVER or {DEFAULT_SERVER})"
    )
    where.add_argument("--local", action="store_true", help="run the tracker in-process, no server")
    parser.add_argument(
        "--ws", action="store_true", help="with a server: stream over one lossless WebSocket instead of REST"
    )
    parser.add_argument(
        "--api-key",
        default=os.environ.get("ASTABSCF_API_KEY"),
        help="API key for the service (default $ASTABSCF_API_KEY)",
    )
    parser.add_argument(
        "--preset", default=None, help="tracker preset (baseline, sr, bs, full, deep, full-deep)"
    )
    parser.add_argument(
        "--config",
        default=None,
        help="more tracker settings as a JSON object, e.g. '{\"learning_rate\": 0.02}'",
    )
    parser.add_argument("--out", type=Path, default=None, help="write the boxes to this .csv or .json file")
    parser.add_argument("--video-out", type=Path, default=None, help="write a video with the boxes drawn")
    parser.add_argument(
        "--retry-deadline",
        type=float,
        default=30.0,
        help="with a server: keep retrying a call the server refused for now (503/429) or could "
        "not be reached for this many seconds in all (default 30)",
    )
    parser.add_argument(
        "--no-retry", action="store_true", help="with a server: fail on the first refusal, no retries"
    )
    parser.add_argument("--max-frames", type=_positive_int, default=None, help="stop after this many frames")
    parser.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return parser


def tracker_config(args: argparse.Namespace) -> dict[str, Any]:
    config: dict[str, Any] = {}
    if args.config:
        try:
            loaded = json.loads(args.config)
        except json.JSONDecodeError as exc:
            raise ValueError(f"--config is not JSON: {exc}") from None
        if not isinstance(loaded, dict):
            raise ValueError("--config must be a JSON object")
        config.update(loaded)
    if args.preset:
        config["preset"] = args.preset
    return config


def show_retry(notice: RetryNotice) -> None:
    """Tell the person at the terminal that a call is being retried (above the progress bar)."""
    from tqdm import tqdm

    tqdm.write(f"astabscf-track: {notice}", file=sys.stderr)


def retry_policy(args: argparse.Namespace) -> RetryPolicy:
    if args.no_retry:
        return NO_RETRY
    return RetryPolicy(deadline_s=args.retry_deadline, on_retry=show_retry)


def make_backend(args: argparse.Namespace) -> Backend:
    config = tracker_config(args)
    if args.local:
        if args.ws:
            raise ValueError("--ws streams to a server; it has no meaning with --local")
        return LocalBackend(config)
    server = args.server or DEFAULT_SERVER
    backend = StreamBackend if args.ws else RestBackend
    return backend(server, args.api_key, config, retry_policy(args))


def csv_columns(several: bool) -> list[str]:
    """One target: v1's columns; several: `target` and `label` after `frame`."""
    return ["frame", *(["target", "label"] if several else []), "x", "y", "w", "h", "confidence", "state"]


def csv_values(r: dict[str, Any], columns: list[str]) -> list:
    text = {**r, **{k: f"{r[k]:.2f}" for k in ("x", "y", "w", "h")}, "confidence": f"{r['confidence']:.4f}"}
    return [text[c] for c in columns]


def write_boxes(path: Path, rows: list[dict[str, Any]], meta: dict[str, Any], several: bool = False) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".json":
        frames = [
            {
                "frame": r["frame"],
                **({"target": r["target"], "label": r["label"]} if several else {}),
                "box": {k: r[k] for k in ("x", "y", "w", "h")},
                "confidence": r["confidence"],
                "state": r["state"],
            }
            for r in rows
        ]
        path.write_text(json.dumps({**meta, "frames": frames}, indent=1))
        return
    columns = csv_columns(several)
    with path.open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(columns)
        for r in rows:
            writer.writerow(csv_values(r, columns))


# One colour per target (BGR), in the order of the boxes; the state shows in the text.
TARGET_COLOURS = [(0, 220, 0), (255, 128, 0), (255, 0, 255), (0, 200, 255), (255, 255, 0), (128, 0, 255)]


class AnnotatedVideo:
    """Writes each frame with every target's box drawn on it, each target in its own colour,
    with its label, state and confidence (one target: green / orange / red by state, as before)."""

    def __init__(self, path: Path, fps: float):
        self.path = path
        self.fps = fps
        self.writer = None

    def write(self, frame: Frame, rows: list[dict[str, Any]]) -> None:
        import cv2

        image = frame.image.copy()
        if self.writer is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            h, w = image.shape[:2]
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), self.fps, (w, h))
            if not self.writer.isOpened():
                raise RuntimeError(f"OpenCV cannot write the video {self.path}")
        if len(rows) == 1:
            row = rows[0]
            colour = (
                (0, 0, 255)
                if row["state"] == "lost"
                else (0, 200, 255)
                if row["state"] == "uncertain"
                else (0, 220, 0)
            )
            x, y, w, h = (int(round(row[k])) for k in ("x", "y", "w", "h"))
            cv2.rectangle(image, (x, y), (x + w, y + h), colour, 2)
            label = f"#{frame.index} {row['state']} {row['confidence']:.2f}"
            cv2.putText(image, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, colour, 2, cv2.LINE_AA)
        else:
            cv2.putText(image, f"#{frame.index}", (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 2)
            for i, row in enumerate(rows):
                colour = TARGET_COLOURS[i % len(TARGET_COLOURS)]
                x, y, w, h = (int(round(row[k])) for k in ("x", "y", "w", "h"))
                cv2.rectangle(image, (x, y), (x + w, y + h), colour, 1 if row["state"] == "lost" else 2)
                text = f"{row['label'] or row['target']} {row['state']} {row['confidence']:.2f}"
                cv2.putText(
                    image, text, (x, max(12, y - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA
                )
        self.writer.write(image)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()


def run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    boxes = args.box
    labels = list(args.label or [])
    if len(labels) > len(boxes):
        raise ValueError(f"{len(labels)} --label for {len(boxes)} --box")
    labels += [None] * (len(boxes) - len(labels))
    several = len(boxes) > 1 or labels[0] is not None  # a label is worth its column
    if args.out is not None and args.out.is_dir():
        raise ValueError(f"--out {args.out} is a folder; give a .csv or .json file")
    source = FrameSource(args.source, args.max_frames)
    backend = make_backend(args)
    video = AnnotatedVideo(args.video_out, source.fps) if args.video_out else None
    rows: list[dict[str, Any]] = []
    started = time.perf_counter()
    frame = None
    stopped: BaseException | None = None
    try:
        with tqdm(
            total=source.count,
            unit="frame",
            disable=args.no_progress,
            file=sys.stderr,
            desc=f"tracking ({backend.name})",
        ) as bar:
            for frame in source:
                got = backend.init(frame, boxes, labels) if frame.index == 0 else backend.update(frame)
                rows.extend(got)
                if video is not None:
                    video.write(frame, got)
                if got:
                    bar.set_postfix(state=got[0]["state"], conf=f"{got[0]['confidence']:.2f}", refresh=False)
                bar.update(1)
    except (Exception, KeyboardInterrupt) as exc:
        stopped = exc  # the frames tracked so far are still saved below
    finally:
        if video is not None:
            video.close()
    elapsed = time.perf_counter() - started
    frames_tracked = len({r["frame"] for r in rows})
    fps = frames_tracked / elapsed if elapsed > 0 else 0.0
    meta = {
        "source": str(args.source),
        "backend": backend.name,
        "first_box": list(boxes[0]),
        **({"first_boxes": [list(b) for b in boxes], "labels": labels} if several else {}),
        "frames_tracked": frames_tracked,
        "fps": round(fps, 2),
        **({"complete": False, "stopped_at_frame": frame.index if frame else 0} if stopped else {}),
    }
    try:
        if args.out and rows:
            write_boxes(args.out, rows, meta, several)
    finally:
        backend.close()
    if stopped is not None:
        where = f"frame {frame.index}" + (f" ({frame.name})" if frame.name else "") if frame else "the start"
        saved = f"; the {frames_tracked} frames before it are in {args.out}" if args.out and rows else ""
        if isinstance(stopped, KeyboardInterrupt):
            print(f"astabscf-track: interrupted at {where}{saved}", file=sys.stderr)
            return 130
        raise RunStopped(f"{where}: {stopped}{saved}") from stopped
    if not rows:
        print(f"{args.source}: no frames", file=sys.stderr)
        return 1
    last = rows[-1]
    print(
        f"{frames_tracked} frames in {elapsed:.1f} s ({fps:.1f} fps) via {backend.name}; last box "
        f"{last['x']:.1f},{last['y']:.1f},{last['w']:.1f},{last['h']:.1f} ({last['state']})",
        file=sys.stderr,
    )
    if not args.out:
        writer = csv.writer(sys.stdout)
        columns = csv_columns(several)
        writer.writerow(columns)
        for r in rows:
            writer.writerow(csv_values(r, columns))
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return run(args)
    except (TrackerClientError, ValueError, OSError, RuntimeError) as exc:
        hint = ""
        cause = exc.__cause__ if isinstance(exc, RunStopped) else exc
        if getattr(cause, "status", None) == 401:
            hint = " (give the service's API key with --api-key or $ASTABSCF_API_KEY)"
        elif getattr(cause, "retry_after_s", None):  # refused for longer than --retry-deadline
            hint = f" (the server says to try again in {cause.retry_after_s:.0f} s)"
        print(f"astabscf-track: {exc}{hint}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
