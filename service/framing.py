"""WebSocket binary framing: [u32 big-endian header length][UTF-8 JSON header][payload bytes].

Header and JPEG travel in one message, so nothing pairs or interleaves text and binary frames.
"""

from __future__ import annotations

import json
import struct

_LEN = struct.Struct(">I")
MAX_HEADER_BYTES = 64 * 1024  # a header is a few dozen bytes; anything huge is garbage


class FramingError(ValueError):
    """The message does not follow the binary framing."""


def _stdlib_dumps(header: dict) -> bytes:
    return json.dumps(header, separators=(",", ":")).encode("utf-8")


def encode_message(header: dict, payload: bytes = b"", *, dumps=_stdlib_dumps) -> bytes:
    """`dumps(header) -> UTF-8 JSON bytes`: the stdlib's by default; the worker channel, whose two
    ends are ours, passes orjson's."""
    head = dumps(header)
    return _LEN.pack(len(head)) + head + payload


def decode_message(message: bytes, *, loads=json.loads) -> tuple[dict, bytes]:
    """Split a binary message into (header dict, payload); raise FramingError when malformed.
    `loads` parses the header (the stdlib's by default, for what clients send)."""
    if len(message) < _LEN.size:
        raise FramingError(f"message of {len(message)} bytes is shorter than the length prefix")
    (head_len,) = _LEN.unpack_from(message)
    if head_len > MAX_HEADER_BYTES:
        raise FramingError(f"header length {head_len} exceeds {MAX_HEADER_BYTES}")
    end = _LEN.size + head_len
    if end > len(message):
        raise FramingError(f"header length {head_len} runs past the message end")
    try:
        header = loads(message[_LEN.size : end].decode("utf-8"))
    except (ValueError, RecursionError) as exc:  # bad UTF-8/JSON, 4300+ digit ints, deep nesting
        raise FramingError(f"header is not UTF-8 JSON: {str(exc)[:200]}") from None
    if not isinstance(header, dict):
        raise FramingError("header must be a JSON object")
    return header, message[end:]
