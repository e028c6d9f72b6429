"""`RawWebSocket`: a WebSocket client that reads nothing unless the test reads (the
flow-control tests' stalled client)."""

from __future__ import annotations

import base64
import os
import socket
import struct

import numpy as np


class RawWebSocket:
    """A minimal RFC 6455 client over a plain socket with a tiny receive buffer. Unlike a library
    client it has no background reader, so when the test does not read, nothing does: the
    server's sends back up exactly as with a stalled browser tab."""

    def __init__(self, port: int, path: str, *, rcvbuf: int = 4096, headers: dict | None = None):
        self.sock = socket.socket()
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(os.urandom(16)).decode()
        extra = "".join(f"{k}: {v}\r\n" for k, v in (headers or {}).items())
        self.sock.sendall(
            f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\n"
            f"Sec-WebSocket-Version: 13\r\n{extra}\r\n".encode()
        )
        head = b""
        while b"\r\n\r\n" not in head:
            chunk = self.sock.recv(1)
            if not chunk:
                raise ConnectionError(f"handshake failed: {head!r}")
            head += chunk
        self.status = int(head.split(b" ", 2)[1])

    def send(self, payload: bytes, opcode: int = 0x2) -> None:
        n = len(payload)
        if n < 126:
            header = bytes([0x80 | opcode, 0x80 | n])
        elif n < 65536:
            header = bytes([0x80 | opcode, 0x80 | 126]) + struct.pack(">H", n)
        else:
            header = bytes([0x80 | opcode, 0x80 | 127]) + struct.pack(">Q", n)
        mask = os.urandom(4)
        masked = (
            bytes(b ^ mask[i % 4] for i, b in enumerate(payload)) if n < 4096 else _xor_mask(payload, mask)
        )
        self.sock.sendall(header + mask + masked)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


def _xor_mask(payload: bytes, mask: bytes) -> bytes:
    data = np.frombuffer(payload, np.uint8)
    tiled = np.resize(np.frombuffer(mask, np.uint8), data.shape)
    return (data ^ tiled).tobytes()
