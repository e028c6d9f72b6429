"""What the fuzz suites share: a small real JPEG with a known target, a live session on it, and
a Hypothesis strategy that damages that JPEG the ways a network or a bad encoder does."""

from __future__ import annotations

import struct

import cv2
import numpy as np
from hypothesis import strategies as st

from helpers.rest import FAST_CONFIG, create_sid


def _base_jpeg() -> bytes:
    rng = np.random.default_rng(3)
    img = (rng.random((96, 128, 3)) * 255).astype(np.uint8)
    cv2.rectangle(img, (40, 30), (80, 70), (0, 200, 90), -1)
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 85])[1].tobytes()


BASE = _base_jpeg()
BASE_BOX = (40.0, 30.0, 40.0, 40.0)  # the green square drawn into BASE


def base_session(url: str) -> str:
    """A new session on BASE, targeting its square (the fuzz suites' live session)."""
    return create_sid(url, BASE, BASE_BOX, FAST_CONFIG)


def with_exif(jpeg: bytes, orientation: int | None, order: str = "MM") -> bytes:
    """`jpeg` with an APP1 Exif segment right after SOI whose IFD0 holds one orientation tag (or
    an unrelated tag, 0x010F, when `orientation` is None), in either TIFF byte order."""
    e = ">" if order == "MM" else "<"
    tag, value = (0x0112, orientation) if orientation is not None else (0x010F, 0)
    tiff = order.encode() + struct.pack(e + "HI", 42, 8) + struct.pack(e + "H", 1)
    tiff += struct.pack(e + "HHIHH", tag, 3, 1, value, 0) + struct.pack(e + "I", 0)
    app1 = b"Exif\x00\x00" + tiff
    return jpeg[:2] + b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1 + jpeg[2:]


def _sof_offset(data: bytes) -> int:
    i = 2
    while i < len(data):
        marker = data[i + 1]
        length = struct.unpack(">H", data[i + 2 : i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            return i + 5  # height, width follow the precision byte
        i += 2 + length
    raise AssertionError("no SOF")


SOF = _sof_offset(BASE)  # where BASE's frame header states its height and width


@st.composite
def mutated_jpegs(draw, base: bytes = BASE):
    """A real JPEG with a few of: byte flips, truncation, a cut-out, junk appended/inserted."""
    data = bytearray(base)
    for _ in range(draw(st.integers(0, 8))):
        pos = draw(st.integers(0, len(data) - 1))
        data[pos] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        data = data[: draw(st.integers(0, len(data)))]
    if draw(st.booleans()) and len(data) > 10:
        a = draw(st.integers(2, len(data) - 1))
        b = draw(st.integers(a, min(len(data), a + 200)))
        del data[a:b]
    if draw(st.booleans()):
        junk = draw(st.binary(max_size=300))
        at = draw(st.integers(0, len(data)))
        data[at:at] = junk
    return bytes(data)
