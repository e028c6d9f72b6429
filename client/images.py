"""Turn what callers hold (JPEG bytes, a file path, a decoded frame) into JPEG bytes to send."""

from __future__ import annotations

from pathlib import Path

import numpy as np

ImageLike = bytes | bytearray | memoryview | str | Path | np.ndarray

JPEG_SOI = b"\xff\xd8"
DEFAULT_JPEG_QUALITY = 90


def to_jpeg(image: ImageLike, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    """JPEG bytes for `image`: bytes pass through, paths are read, arrays (BGR/grey) are encoded.

    Non-JPEG files (PNG frames of an image folder) are decoded and re-encoded, because the service
    accepts only JPEG.
    """
    if isinstance(image, (bytes, bytearray, memoryview)):
        data = bytes(image)
        if not data.startswith(JPEG_SOI):
            raise ValueError("image bytes are not a JPEG (no SOI marker)")
        return data
    if isinstance(image, (str, Path)):
        data = Path(image).read_bytes()
        if data.startswith(JPEG_SOI):
            return data
        return encode_array(decode_jpeg_or_any(data), quality)
    if isinstance(image, np.ndarray):
        return encode_array(image, quality)
    raise TypeError(f"cannot send an image of type {type(image).__name__}")


def encode_array(frame: np.ndarray, quality: int = DEFAULT_JPEG_QUALITY) -> bytes:
    import cv2

    if frame.dtype != np.uint8 or frame.ndim not in (2, 3):
        raise ValueError("frame must be an HxW or HxWx3 uint8 array")
    ok, buffer = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV could not encode the frame as JPEG")
    return buffer.tobytes()


def decode_jpeg_or_any(data: bytes) -> np.ndarray:
    import cv2

    frame = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if frame is None:
        raise ValueError("image bytes could not be decoded")
    return frame


def box_to_form(box) -> str:
    """The `box` form field of create / re-init: "x,y,w,h"."""
    x, y, w, h = (float(v) for v in box)
    return f"{x:g},{y:g},{w:g},{h:g}"


def box_to_json(box) -> list[float]:
    """A box as the WebSocket headers carry it: [x, y, w, h]."""
    return [float(v) for v in box]
