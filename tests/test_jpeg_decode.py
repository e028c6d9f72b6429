"""The worker's JPEG decode: simplejpeg for upright JPEGs, OpenCV for everything else, and in
every case exactly the frame `cv2.imdecode(..., IMREAD_COLOR)` gives a library user; and the
EXIF orientation reader both the decode and the API process's frame-size checks rely on."""

from __future__ import annotations

import struct

import cv2
import numpy as np
import pytest

from service.jpeg import check_jpeg, exif_orientation, read_headers
from service.step import decode_jpeg

from helpers.data import require_data
from helpers.fuzz import with_exif


def _opencv(jpeg: bytes):
    return cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)


def _same_as_opencv(jpeg: bytes) -> None:
    ours, theirs = decode_jpeg(jpeg), _opencv(jpeg)
    if theirs is None:
        assert ours is None
    else:
        assert ours is not None and ours.dtype == np.uint8 and ours.shape == theirs.shape
        assert np.array_equal(ours, theirs)


def _encode(image: np.ndarray, *params) -> bytes:
    ok, buf = cv2.imencode(".jpg", image, list(params))
    assert ok
    return buf.tobytes()


@pytest.fixture(scope="module")
def texture() -> np.ndarray:
    rng = np.random.default_rng(7)
    base = cv2.resize(
        rng.integers(0, 255, (12, 16, 3), dtype=np.uint8), (160, 120), interpolation=cv2.INTER_CUBIC
    )
    return np.clip(base.astype(int) + rng.integers(-20, 20, base.shape), 0, 255).astype(np.uint8)


def test_real_frames_decode_as_opencv_decodes_them(jpeg_sequence):
    for jpeg in jpeg_sequence.frames:
        assert exif_orientation(jpeg) == 1 and not read_headers(jpeg).exif  # the simplejpeg path
        _same_as_opencv(jpeg)


def test_dev_set_files_decode_as_opencv_decodes_them():
    """The data set's own JPEGs (several encoders, many with an EXIF block), a few per sequence."""
    sequences = require_data() / "sequences"
    checked = 0
    for seq in sorted(p for p in sequences.iterdir() if p.is_dir()):
        files = sorted(seq.rglob("*.jpg"))
        for path in files[:: max(1, len(files) // 4)][:4]:
            _same_as_opencv(path.read_bytes())
            checked += 1
    assert checked >= 26


@pytest.mark.parametrize(
    "variant",
    ["grey", "progressive", "444", "422-odd-size", "restart-markers", "quality-30", "1x1"],
)
def test_encodings_decode_as_opencv_decodes_them(texture, variant):
    image, params = texture, []
    if variant == "grey":
        image = cv2.cvtColor(texture, cv2.COLOR_BGR2GRAY)
    elif variant == "progressive":
        params = [cv2.IMWRITE_JPEG_PROGRESSIVE, 1]
    elif variant == "444":
        params = [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
    elif variant == "422-odd-size":
        image = texture[:97, :133]
        params = [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422]
    elif variant == "restart-markers":
        params = [cv2.IMWRITE_JPEG_RST_INTERVAL, 2]
    elif variant == "quality-30":
        params = [cv2.IMWRITE_JPEG_QUALITY, 30]
    elif variant == "1x1":
        image = texture[:1, :1]
    _same_as_opencv(_encode(image, *params))


@pytest.mark.parametrize("orientation", [None, 1, 2, 3, 4, 5, 6, 7, 8])
@pytest.mark.parametrize("order", ["MM", "II"])
def test_exif_orientations_decode_as_opencv_decodes_them(texture, orientation, order):
    """OpenCV turns the frame by its EXIF orientation (5-8 swap width and height); simplejpeg
    would not, so those go to OpenCV."""
    jpeg = with_exif(_encode(texture), orientation, order)
    assert exif_orientation(jpeg) == (orientation or 1)
    _same_as_opencv(jpeg)
    if orientation in (5, 6, 7, 8):
        assert decode_jpeg(jpeg).shape[:2] == texture.shape[1::-1]


def test_broken_files_are_none_or_as_opencv_makes_them(texture):
    jpeg = _encode(texture)
    for cut in (0.3, 0.9, 0.99):
        _same_as_opencv(jpeg[: int(len(jpeg) * cut)])
    damaged = bytearray(jpeg)
    damaged[len(jpeg) // 2 : len(jpeg) // 2 + 40] = b"\x00" * 40
    _same_as_opencv(bytes(damaged))
    assert decode_jpeg(b"\xff\xd8 not a jpeg") is None


def test_exif_orientation_reader_on_odd_headers(texture):
    jpeg = _encode(texture)
    assert exif_orientation(jpeg) == 1  # JFIF APP0 only
    exif = with_exif(jpeg, 6)
    app0_first = exif[:2] + jpeg[2 : 4 + int.from_bytes(jpeg[4:6], "big")] + exif[2:]
    assert exif_orientation(app0_first) == 6  # found after another segment
    broken = exif.replace(b"MM\x00\x2a", b"MM\x00\x2b", 1)  # not a TIFF header
    assert exif_orientation(broken) is None
    truncated = exif[: exif.index(b"Exif") + 12]
    assert exif_orientation(truncated) in (None, 1)
    assert exif_orientation(b"\xff\xd8") == 1


def test_read_headers_gives_the_frame_size_the_decoder_reads(jpeg_sequence, texture):
    import simplejpeg

    jpegs = [*jpeg_sequence.frames[:3], _encode(texture[:97, :133]), with_exif(_encode(texture), 6, "II")]
    for jpeg in jpegs:
        height, width, _, _ = simplejpeg.decode_jpeg_header(jpeg)
        assert read_headers(jpeg)[1:3] == (width, height)
    assert read_headers(b"\xff\xd8\xff\xd9") == (1, 0, 0, False)


def _exif_segment(entries: list[tuple[int, int, bytes]], order: str = "MM") -> bytes:
    """An APP1 Exif segment whose IFD0 has `entries` (tag, type, the 4-byte value field)."""
    e = ">" if order == "MM" else "<"
    tiff = order.encode() + struct.pack(e + "HI", 42, 8) + struct.pack(e + "H", len(entries))
    for tag, kind, value in entries:
        tiff += struct.pack(e + "HHI", tag, kind, 1) + value
    tiff += struct.pack(e + "I", 0)
    app1 = b"Exif\x00\x00" + tiff
    return b"\xff\xe1" + struct.pack(">H", len(app1) + 2) + app1


@pytest.mark.parametrize(
    "segments, expected",
    [
        # a LONG orientation: OpenCV reads the entry's first 16 bits, so little-endian 6 turns
        ([_exif_segment([(0x0112, 4, struct.pack("<I", 6))], "II")], 6),
        # the first Exif segment has no orientation, a later one does
        (
            [
                _exif_segment([(0x010F, 2, b"abc\x00")]),
                _exif_segment([(0x0112, 3, struct.pack(">HH", 8, 0))]),
            ],
            8,
        ),
    ],
    ids=["long-orientation", "second-segment"],
)
def test_unusual_exif_blocks_are_read_as_opencv_reads_them(texture, segments, expected):
    plain = _encode(texture)
    jpeg = plain[:2] + b"".join(segments) + plain[2:]
    assert exif_orientation(jpeg) == expected
    _same_as_opencv(jpeg)
    checked = check_jpeg(jpeg, max_bytes=1 << 20, max_pixels=1 << 24)
    frame = decode_jpeg(jpeg)
    assert (frame.shape[1], frame.shape[0]) == (checked.width, checked.height)
