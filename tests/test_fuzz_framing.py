"""Property-based tests (Hypothesis) of the WebSocket binary framing
`[u32 big-endian header length][UTF-8 JSON header][payload]`, in-process and on a live stream.

Properties:
- encode -> decode is the identity for every JSON-object header and every payload;
- decode of any bytes returns (dict, bytes) or raises FramingError, nothing else;
- on a live lossless stream, every binary or text message gets exactly one reply (`result` or
  `error` with a documented code), the stream stays open, and the session's version rises only
  with `result`s for new seqs (the last seq again is a replay of the stored result).
  Afterwards the service is ready and counted no internal error.
"""

from __future__ import annotations

import json
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.sync.client import connect

from service.framing import MAX_HEADER_BYTES, FramingError, decode_message, encode_message

from helpers.fuzz import BASE, base_session, mutated_jpegs
from helpers.rest import info

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**63 - 1),
    st.floats(allow_nan=False, allow_infinity=False),
    st.text(max_size=30),
)
json_values = st.recursive(
    json_scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5), st.dictionaries(st.text(max_size=10), inner, max_size=5)
    ),
    max_leaves=20,
)
headers = st.dictionaries(st.text(max_size=12), json_values, max_size=6)


@settings(max_examples=300, deadline=None)
@given(header=headers, payload=st.binary(max_size=2048))
def test_roundtrip(header, payload):
    message = encode_message(header, payload)
    assert struct.unpack(">I", message[:4])[0] == len(message) - 4 - len(payload)
    assert decode_message(message) == (header, payload)


def _prefixed(body: bytes, declared: int | None = None) -> bytes:
    return struct.pack(">I", len(body) if declared is None else declared) + body


near_valid = st.one_of(
    st.binary(max_size=64),  # anything
    st.binary(max_size=200).map(_prefixed),  # right length
    st.tuples(st.binary(max_size=64), st.integers(0, 2**32 - 1)).map(  # wrong length
        lambda t: _prefixed(t[0], t[1])
    ),
    st.text(max_size=80).map(lambda s: _prefixed(s.encode("utf-8", "surrogatepass"))),
    json_values.map(lambda v: _prefixed(json.dumps(v).encode())),  # not an object
    st.integers(0, 10).map(lambda n: _prefixed(b"[" * (n * 5000))),  # deep nesting
    st.integers(4000, 6000).map(lambda n: _prefixed(b'{"seq":' + b"9" * n + b"}")),  # huge int
)


@settings(max_examples=400, deadline=None)
@given(message=near_valid)
def test_decode_accepts_or_raises_framing_error(message):
    try:
        header, payload = decode_message(message)
    except FramingError:
        return
    assert isinstance(header, dict) and isinstance(payload, bytes)
    (n,) = struct.unpack(">I", message[:4])
    assert n <= MAX_HEADER_BYTES and payload == message[4 + n :]


# ---------------------------------------------------------------- a live stream


@pytest.fixture(scope="module")
def stream(memory_replica):
    sid = base_session(memory_replica.url)
    with connect(f"{memory_replica.ws_url}/v1/sessions/{sid}/stream?mode=lossless", max_size=None) as ws:
        hello = json.loads(ws.recv(timeout=10))
        assert hello["type"] == "hello"
        yield {"ws": ws, "sid": sid, "results": 0, "seq": 0}


WS_CODES = {
    "bad_request",
    "stale_frame",
    "unsupported_media_type",
    "invalid_image",
    "image_too_large",
    "invalid_box",
    "frame_size_mismatch",
    "payload_too_large",
}

frame_headers = st.fixed_dictionaries(
    {"type": st.sampled_from(["frame", "reinit", "init", "config", "bogus"])},
    optional={
        "seq": st.one_of(st.integers(-5, 2**60), json_values),
        "box": st.one_of(st.lists(st.floats(-1e3, 1e3), min_size=0, max_size=5), json_values),
        "ts_ms": json_values,
    },
)
ws_messages = st.one_of(
    st.tuples(frame_headers, st.one_of(mutated_jpegs(), st.binary(max_size=300))).map(
        lambda t: ("bin", encode_message(*t))
    ),
    near_valid.map(lambda m: ("bin", m)),
    st.one_of(st.text(max_size=100), json_values.map(json.dumps)).map(lambda t: ("text", t)),
)


@settings(
    max_examples=80,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(kind_message=ws_messages)
def test_live_stream_answers_every_message_and_survives(memory_replica, stream, kind_message):
    kind, message = kind_message
    if kind == "text":
        try:
            if json.loads(message).get("type") == "close":
                return  # a real close request: not what this property is about
        except (ValueError, AttributeError):
            pass
    ws = stream["ws"]
    ws.send(message)
    reply = json.loads(ws.recv(timeout=30))
    assert reply["type"] in ("result", "error"), reply
    if reply["type"] == "result" and reply["seq"] > stream["seq"]:
        stream["results"] += 1  # a new frame applied
        stream["seq"] = reply["seq"]
    elif reply["type"] == "result":
        assert reply["seq"] == stream["seq"], reply  # the last seq again: a stored replay
    else:
        assert reply["code"] in WS_CODES, reply
    body = info(memory_replica.url, stream["sid"]).json()
    assert body["version"] == 1 + stream["results"], (body, reply)


def test_service_fine_after_fuzzing(memory_replica, stream):
    ws = stream["ws"]
    ws.send(encode_message({"type": "frame", "seq": stream["seq"] + 1}, BASE))
    reply = json.loads(ws.recv(timeout=30))
    assert reply["type"] == "result", reply
    m = memory_replica.metrics()
    assert m.get('tracker_errors_total{code="internal"}', 0) == 0
    assert m["tracker_ws_connections"] == 1
    assert "Traceback" not in memory_replica.log_tail(200_000)
