"""The versioned state codec: round trip and rejection of malformed blobs."""

import json
import struct

import numpy as np
import pytest

from core.errors import StateFormatError
from core.state import FORMAT_VERSION, decode, encode


def _arrays():
    rng = np.random.default_rng(0)
    return {
        "spectrum": (rng.standard_normal((3, 4, 3)) + 1j * rng.standard_normal((3, 4, 3))).astype(
            np.complex64
        ),
        "weights": rng.standard_normal((5, 2)).astype(np.float32),
        "mask": np.array([[True, False]]),
        "empty": np.zeros((0, 3), np.float32),
    }


def test_roundtrip_is_exact():
    arrays = _arrays()
    header = {"scalars": {"pos_y": 0.1 + 0.2, "age": 3, "state": "tracking"}, "config": {"preset": "full"}}
    blob = encode(header, arrays)
    out_header, out_arrays = decode(blob)
    assert out_header["scalars"] == header["scalars"] and out_header["config"] == header["config"]
    assert out_header["format"] == "astabscf-state" and out_header["v"] == FORMAT_VERSION == 2
    for name, arr in arrays.items():
        assert out_arrays[name].dtype == arr.dtype and out_arrays[name].shape == arr.shape
        assert np.array_equal(out_arrays[name], arr)
    assert struct.unpack_from("<I", blob)[0] == len(json.dumps(out_header, separators=(",", ":")))


def _reencode_header(blob, mutate):
    (n,) = struct.unpack_from("<I", blob)
    header = json.loads(blob[4 : 4 + n])
    mutate(header)
    head = json.dumps(header).encode()
    return struct.pack("<I", len(head)) + head + blob[4 + n :]


@pytest.mark.parametrize(
    "mutate",
    [
        lambda h: h.update(v=1),  # an older release's state
        lambda h: h.update(v=FORMAT_VERSION + 1),
        lambda h: h.update(format="other"),
        lambda h: h.pop("arrays"),
        lambda h: h["arrays"].update(weights=["<f4", [5, 3], 0, 40]),  # size mismatch
        lambda h: h["arrays"].update(weights=["|O", [5, 2], 0, 40]),  # object dtype
        lambda h: h["arrays"].update(weights=["<f4", [5, 2], 10**9, 40]),  # past the end
        lambda h: h["arrays"].update(weights=["<f4", [-5, 2], 0, 40]),
        lambda h: h["arrays"].update(weights="nonsense"),
    ],
)
def test_rejects_malformed_headers(mutate):
    blob = _reencode_header(encode({}, _arrays()), mutate)
    with pytest.raises(StateFormatError):
        decode(blob)


@pytest.mark.parametrize(
    "blob", [b"", b"\x01\x00", b"\xff\xff\xff\xff" + b"x" * 10, struct.pack("<I", 3) + b"{x}", "text"]
)
def test_rejects_garbage(blob):
    with pytest.raises(StateFormatError):
        decode(blob)


def test_truncated_payload_is_rejected():
    blob = encode({}, _arrays())
    with pytest.raises(StateFormatError):
        decode(blob[:-8])


def test_an_older_version_is_refused_with_a_reason():
    blob = _reencode_header(encode({}, _arrays()), lambda h: h.update(v=1))
    with pytest.raises(
        StateFormatError, match=r"version 1: this release reads version 2.*start the session again"
    ):
        decode(blob)
