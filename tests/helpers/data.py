"""The shared data set the tests read (OTB sequences, videos), and real frames as JPEG.

The sequences are not part of the repository: they are looked for in `shared/data` beside the
checkout, and every test that needs them skips with that path when they are absent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
DATA_DIR = REPO.parent / "shared" / "data"
SEQUENCES_DIR = DATA_DIR / "sequences"
VIDEOS_DIR = DATA_DIR / "videos"


def require_data() -> Path:
    """DATA_DIR, or skip the calling test when the sequences are not there."""
    if not SEQUENCES_DIR.is_dir():
        pytest.skip(f"shared data not found at {SEQUENCES_DIR} (clone shared/ beside the repo)")
    return DATA_DIR


@dataclass
class JpegSequence:
    name: str
    frames: list[bytes]  # JPEG bytes, as a client would send them
    first_box: tuple[float, float, float, float]  # 0-based x, y, w, h
    width: int
    height: int


def load_jpeg_sequence(
    name: str = "Crossing", n: int = 40, size: tuple[int, int] | None = None, quality: int = 90
) -> JpegSequence:
    """First `n` frames of a shared sequence re-encoded as JPEG (optionally resized to `size`,
    with the ground-truth box scaled along)."""
    import cv2

    seq_dir = require_data() / "sequences" / name
    paths = sorted((seq_dir / "img").glob("*.jpg"))[:n]
    gt_line = (seq_dir / "groundtruth_rect.txt").read_text().splitlines()[0]
    x, y, w, h = (float(v) for v in gt_line.replace("\t", ",").replace(" ", ",").split(",")[:4])
    box = (x - 1.0, y - 1.0, w, h)  # OTB is 1-based
    frames = []
    width = height = 0
    for path in paths:
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if size is not None:
            sx, sy = size[0] / img.shape[1], size[1] / img.shape[0]
            if not frames:
                box = (box[0] * sx, box[1] * sy, box[2] * sx, box[3] * sy)
            img = cv2.resize(img, size, interpolation=cv2.INTER_AREA)
        height, width = img.shape[:2]
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
        assert ok
        frames.append(buf.tobytes())
    return JpegSequence(name, frames, box, width, height)
