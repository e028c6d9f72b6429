"""The WebSocket binary framing of docs/api.md: [u32 BE header length][UTF-8 JSON header][JPEG].

The service has its own reader of this format (service/framing.py); the client keeps this small
writer so that it installs and runs without the server packages.
"""

from __future__ import annotations

import json
import struct
from typing import Any

_LENGTH = struct.Struct(">I")


def encode_frame_message(header: dict[str, Any], jpeg: bytes = b"") -> bytes:
    """One binary message: the header's byte length, the compact JSON header, then the JPEG."""
    header_bytes = json.dumps(header, separators=(",", ":")).encode("utf-8")
    return _LENGTH.pack(len(header_bytes)) + header_bytes + bytes(jpeg)


def decode_frame_message(message: bytes) -> tuple[dict[str, Any], bytes]:
    """Inverse of encode_frame_message (used by tests and by tools that record streams)."""
    if len(message) < _LENGTH.size:
        raise ValueError("message shorter than its length prefix")
    (header_length,) = _LENGTH.unpack_from(message)
    end = _LENGTH.size + header_length
    if end > len(message):
        raise ValueError("header length runs past the end of the message")
    header = json.loads(message[_LENGTH.size : end].decode("utf-8"))
    if not isinstance(header, dict):
        raise ValueError("header is not a JSON object")
    return header, message[end:]
