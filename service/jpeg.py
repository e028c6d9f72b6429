"""Cheap JPEG checks on the event loop, before any worker decodes a single pixel.

A JPEG header says how large the decoded image will be; reading it takes microseconds, so a
decompression bomb (a small file that decodes to gigabytes) is refused before it is decoded.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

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
    """Validate size, SOI marker and header dimensions; return the size of the frame the worker
    will decode: the header's, turned by the EXIF orientation as OpenCV turns the pixels.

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
    if exif_orientation(data) in (5, 6, 7, 8):  # OpenCV will turn it a quarter: the frame's size
        width, height = height, width
    info = JpegInfo(int(width), int(height))
    if info.pixels > max_pixels:
        raise ServiceError("image_too_large", f"{width}x{height} = {info.pixels} pixels, limit {max_pixels}")
    return info


class JpegHeaders(NamedTuple):
    orientation: int | None  # as `exif_orientation` gives it
    width: int  # as the first frame header (SOFn) stores them; 0 x 0 when there is none
    height: int
    exif: bool  # an APP1 Exif segment is there (orientation tag or not)


def exif_orientation(data: bytes) -> int | None:
    """The EXIF orientation of a JPEG (1-8; 1 = stored upright, also when there is no EXIF block
    or no such tag) from the first APP1 `Exif` segment before the scan that has the tag, read as
    OpenCV reads it (the entry's first 16 bits, whatever its type); None when a segment is
    malformed before one gives the tag. OpenCV's imdecode turns the pixels by it (5-8 swap
    width and height), so the frame-size checks must know it. OpenCV's own EXIF parser differs
    on malformed blocks (it gives up on an IFD at any entry it cannot read): such files may
    still decode to another size than the check says."""
    return read_headers(data).orientation


def read_headers(data: bytes) -> JpegHeaders:
    """The EXIF orientation and the stored frame size from one walk over the segments before
    the scan: a few microseconds, no decoder involved."""
    orientation: int | None = 1
    settled = exif = False
    width = height = 0
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            break  # not a marker where one should be: no header to read further
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte before a marker
            i += 1
            continue
        if marker in (0x01, 0xD8) or 0xD0 <= marker <= 0xD7:  # markers without a length
            i += 2
            continue
        if marker in (0xDA, 0xD9):  # start of scan / end of image: the headers are over
            break
        length = int.from_bytes(data[i + 2 : i + 4], "big")
        if length < 2:
            break
        if marker == 0xE1 and data[i + 4 : i + 10] == b"Exif\x00\x00":
            exif = True
            if not settled:
                found = _tiff_orientation(data[i + 10 : i + 2 + length])
                if found != 0:  # 0: no orientation tag here, a later segment may have one
                    orientation, settled = found, True
        elif 0xC0 <= marker <= 0xCF and marker not in (0xC4, 0xC8, 0xCC) and not width and i + 9 <= n:
            height = int.from_bytes(data[i + 5 : i + 7], "big")
            width = int.from_bytes(data[i + 7 : i + 9], "big")
        i += 2 + length
    return JpegHeaders(orientation, width, height, exif)


def _tiff_orientation(tiff: bytes) -> int | None:
    """Tag 0x0112 of IFD0 in an EXIF TIFF block: its first 16 bits (as OpenCV reads it), 0 when
    the tag is absent, None when the block is malformed."""
    order: Literal["little", "big"]
    if tiff[:2] == b"II":
        order = "little"
    elif tiff[:2] == b"MM":
        order = "big"
    else:
        return None
    if len(tiff) < 8 or int.from_bytes(tiff[2:4], order) != 42:
        return None
    ifd = int.from_bytes(tiff[4:8], order)
    if ifd + 2 > len(tiff):
        return None
    count = int.from_bytes(tiff[ifd : ifd + 2], order)
    for k in range(count):
        entry = tiff[ifd + 2 + 12 * k : ifd + 14 + 12 * k]
        if len(entry) < 12:
            return None
        if int.from_bytes(entry[0:2], order) == 0x0112:
            return int.from_bytes(entry[8:10], order)
    return 0


def check_frame_size(info: JpegInfo, expected: dict | None, **extra) -> None:
    """409 frame_size_mismatch when the session's frame size is known and differs (`extra`: the
    problem document's extension members, such as `session_id`)."""
    if expected is None:
        return
    if (info.width, info.height) != (expected["w"], expected["h"]):
        raise ServiceError(
            "frame_size_mismatch",
            f"frame is {info.width}x{info.height}, session frames are "
            f"{expected['w']}x{expected['h']}; re-init the target to change resolution",
            **extra,
        )
