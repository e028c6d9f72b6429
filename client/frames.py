"""Frame sources for the command line: a video file, or a folder of images in name order."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp")


@dataclass
class Frame:
    index: int
    image: np.ndarray  # HxWx3 BGR, as cv2 decodes it
    jpeg: bytes | None = None  # the original bytes when the source already is a JPEG file
    name: str | None = None  # the image file's name (folders), for messages about this frame


class FrameSource:
    """Iterates the frames of `path`; `count` is the number expected (None when unknown)."""

    def __init__(self, path: str | Path, max_frames: int | None = None):
        self.path = Path(path)
        self.max_frames = max_frames
        self.fps = 30.0
        self.files: list[Path] | None = None
        if self.path.is_dir():
            self.files = _image_files(self.path)
            if not self.files and (self.path / "img").is_dir():
                self.files = _image_files(self.path / "img")  # OTB layout: SEQ/img/0001.jpg
            if not self.files:
                raise ValueError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {self.path}")
            self.count: int | None = len(self.files)
        elif self.path.is_file():
            import cv2

            capture = cv2.VideoCapture(str(self.path))
            if not capture.isOpened():
                raise ValueError(f"OpenCV cannot open the video {self.path}")
            reported = int(capture.get(cv2.CAP_PROP_FRAME_COUNT))
            self.fps = float(capture.get(cv2.CAP_PROP_FPS)) or 30.0
            capture.release()
            self.count = reported if reported > 0 else None
        else:
            raise FileNotFoundError(f"{self.path} is neither a video file nor a folder")
        if max_frames is not None and self.count is not None:
            self.count = min(self.count, max_frames)

    def __iter__(self) -> Iterator[Frame]:
        frames = self._folder_frames() if self.files is not None else self._video_frames()
        for frame in frames:
            if self.max_frames is not None and frame.index >= self.max_frames:
                return
            yield frame

    def _folder_frames(self) -> Iterator[Frame]:
        import cv2

        for index, path in enumerate(self.files or []):
            data = path.read_bytes()
            image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            if image is None:
                raise ValueError(f"cannot decode {path}")
            is_jpeg = data.startswith(b"\xff\xd8")
            yield Frame(index, image, data if is_jpeg else None, path.name)

    def _video_frames(self) -> Iterator[Frame]:
        import cv2

        capture = cv2.VideoCapture(str(self.path))
        try:
            index = 0
            while True:
                ok, image = capture.read()
                if not ok:
                    return
                yield Frame(index, image)
                index += 1
        finally:
            capture.release()


def _image_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
