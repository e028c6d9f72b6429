"""Versioned binary codec for tracker state (never pickle).

Layout::

    u32 little-endian header length L
    L bytes of UTF-8 JSON header:
        {"format": "astabscf-state", "v": 2,
         "arrays": {name: [dtype, shape, offset, nbytes]}, ...any other JSON fields...}
    raw little-endian array buffers, at the offsets given (relative to the end of the header)

Decoding uses ``np.frombuffer`` only; every field is checked first so that a malformed or hostile
blob raises :class:`StateFormatError` instead of failing inside numpy.
"""

from __future__ import annotations

import json
import math
import struct

import numpy as np

from core.errors import StateFormatError

FORMAT_NAME = "astabscf-state"
# v2: the tracker's scalars gained the PSR reference and the re-detection anchor (psr_ref,
# anchor_y, anchor_x); a v1 blob cannot be continued, and says so.
FORMAT_VERSION = 2
# Only plain numeric dtypes may travel; object/structured dtypes could smuggle anything.
ALLOWED_DTYPES = frozenset({"<f4", "<f8", "<c8", "<c16", "<i4", "<i8", "<u4", "|u1", "|b1"})
MAX_HEADER_BYTES = 1 << 20
# The tracker's arrays have at most 4 dimensions and no side past a few thousand; anything beyond
# these is not a state this code wrote (numpy refuses more than 64 dimensions with a ValueError).
MAX_ARRAY_DIMS = 8
MAX_ARRAY_SIDE = 1 << 20


def _canonical_dtype(arr: np.ndarray) -> np.dtype:
    dtype = arr.dtype.newbyteorder("<") if arr.dtype.byteorder == ">" else arr.dtype
    if dtype.str not in ALLOWED_DTYPES:
        raise TypeError(f"dtype {arr.dtype} cannot be stored in a state blob")
    return dtype


def encode(header: dict, arrays: dict[str, np.ndarray]) -> bytes:
    """Serialise a JSON-able header and named arrays into one blob."""
    table = {}
    buffers = []
    offset = 0
    for name, arr in arrays.items():
        arr = np.asarray(arr)
        dtype = _canonical_dtype(arr)
        raw = np.ascontiguousarray(arr, dtype=dtype).tobytes()
        table[name] = [dtype.str, list(arr.shape), offset, len(raw)]
        buffers.append(raw)
        offset += len(raw)
    full_header = dict(header)
    full_header.update({"format": FORMAT_NAME, "v": FORMAT_VERSION, "arrays": table})
    head = json.dumps(full_header, separators=(",", ":"), allow_nan=False).encode("utf-8")
    return struct.pack("<I", len(head)) + head + b"".join(buffers)


def decode(blob: bytes) -> tuple[dict, dict[str, np.ndarray]]:
    """Inverse of :func:`encode`; arrays are read-only views into ``blob``."""
    if not isinstance(blob, (bytes, bytearray, memoryview)):
        raise StateFormatError(f"state must be bytes, got {type(blob).__name__}")
    blob = bytes(blob)
    if len(blob) < 4:
        raise StateFormatError("state blob too short for its header length")
    (head_len,) = struct.unpack_from("<I", blob, 0)
    if head_len > MAX_HEADER_BYTES or 4 + head_len > len(blob):
        raise StateFormatError(f"state header length {head_len} does not fit the blob")
    try:
        header = json.loads(blob[4 : 4 + head_len].decode("utf-8"))
    except (UnicodeDecodeError, ValueError, RecursionError) as exc:
        # ValueError: JSON errors, and integers past Python's digit limit; RecursionError: deep
        # nesting. A hostile header is a format error like any other, never a crash.
        raise StateFormatError(f"state header is not valid JSON: {type(exc).__name__}: {exc}"[:300]) from None
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise StateFormatError("not an astabscf-state blob")
    if header.get("v") != FORMAT_VERSION:
        raise StateFormatError(
            f"unsupported state version {header.get('v')!r}: this release reads version {FORMAT_VERSION} "
            "(a state written by another release cannot be continued; start the session again)"
        )
    table = header.get("arrays")
    if not isinstance(table, dict):
        raise StateFormatError("state header has no array table")
    payload = memoryview(blob)[4 + head_len :]
    arrays = {}
    for name, entry in table.items():
        arrays[name] = _read_array(name, entry, payload)
    return header, arrays


def _read_array(name: str, entry, payload: memoryview) -> np.ndarray:
    if not (isinstance(entry, list) and len(entry) == 4):
        raise StateFormatError(f"array {name!r}: bad table entry")
    dtype_str, shape, offset, nbytes = entry
    if dtype_str not in ALLOWED_DTYPES:
        raise StateFormatError(f"array {name!r}: dtype {dtype_str!r} not allowed")
    if not (
        isinstance(shape, list)
        and len(shape) <= MAX_ARRAY_DIMS
        and all(isinstance(d, int) and not isinstance(d, bool) and 0 <= d <= MAX_ARRAY_SIDE for d in shape)
    ):
        raise StateFormatError(f"array {name!r}: bad shape {shape!r:.80}")
    for value in (offset, nbytes):
        if not isinstance(value, int) or isinstance(value, bool) or value < 0:
            raise StateFormatError(f"array {name!r}: bad offset/size")
    dtype = np.dtype(dtype_str)
    if math.prod(shape) * dtype.itemsize != nbytes:
        raise StateFormatError(f"array {name!r}: size {nbytes} does not match shape {shape} x {dtype}")
    if offset + nbytes > len(payload):
        raise StateFormatError(f"array {name!r}: data runs past the end of the blob")
    return np.frombuffer(payload[offset : offset + nbytes], dtype=dtype).reshape(shape)
