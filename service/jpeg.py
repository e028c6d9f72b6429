"""Cheap JPEG checks on the event loop, before any worker decodes a single pixel.

A JPEG header says how large the decoded image will be; reading it takes microseconds, so a
decompression bomb (a small file that decodes to gigabytes) is refused before it is decoded.
"""

from __future__ import annotations

from dataclasses import dataclass

import simplejpeg

from service.errors import ServiceError

SOI = b"\xff\xd8"


@dataclass(frozen=True)
class JpegInfo:
    width: int
    height: int

    @property
    def pixels(self) -> int:
        return self.width * self.height


def check_jpeg(data: bytes, *, max_bytes: int, max_pixels: int) -> JpegInfo:
    """Validate size, SOI marker and header dimensions; return the frame size from the header.

    Raises ServiceError: payload_too_large, unsupported_media_type (not a JPEG at all),
    invalid_image (starts like a JPEG but the header is unreadable), image_too_large.
    """
    if len(data) > max_bytes:
        raise ServiceError("payload_too_large", f"image is {len(data)} bytes, limit {max_bytes}")
    if not data.startswith(SOI):
        raise ServiceError("unsupported_media_type", "body is not a JPEG (no SOI marker); send image/jpeg")
    try:
        height, width, _colorspace, _subsampling = simplejpeg.decode_jpeg_header(data)
    except ValueError as exc:
        raise ServiceError("invalid_image", f"unreadable JPEG header: {exc}") from None
    if width <= 0 or height <= 0:
        raise ServiceError("invalid_image", f"JPEG header gives {width}x{height}")
    info = JpegInfo(int(width), int(height))
    if info.pixels > max_pixels:
        raise ServiceError("image_too_large", f"{width}x{height} = {info.pixels} pixels, limit {max_pixels}")
    return info


def check_frame_size(info: JpegInfo, expected: dict | None) -> None:
    """409 frame_size_mismatch when the session's frame size is known and differs."""
    if expected is None:
        return
    if (info.width, info.height) != (expected["w"], expected["h"]):
        raise ServiceError(
            "frame_size_mismatch",
            f"frame is {info.width}x{info.height}, session frames are "
            f"{expected['w']}x{expected['h']}; re-init the target to change resolution",
        )
