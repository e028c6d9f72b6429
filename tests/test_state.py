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


@pytest.mark.parametrize(
    "header",
    [
        b"[" * 100_000 + b"]" * 100_000,  # RecursionError in the JSON reader
        b'{"format":"astabscf-state","v":' + b"1" * 5000 + b"}",  # past Python's int digit limit
        b'{"format":"astabscf-state","v":2,"arrays":{"a":["<f4",[' + b",".join([b"1"] * 65) + b"],0,4]}}",
        b'{"format":"astabscf-state","v":2,"arrays":{"a":["<f4",[0,'
        + b",".join([b"10" * 6] * 3)
        + b"],0,0]}}",
    ],
)
def test_hostile_headers_are_format_errors_not_crashes(header):
    """Every malformed blob is a StateFormatError (a 500 `internal` with a reason in the
    service), never another exception from json or numpy."""
    with pytest.raises(StateFormatError):
        decode(struct.pack("<I", len(header)) + header + b"\0" * 4)


def _tracker_blob(preset="full", **config):
    from core import Tracker, TrackerConfig

    rng = np.random.default_rng(1)
    frame = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    tracker = Tracker(TrackerConfig(preset=preset, **config))
    tracker.init(frame, (60.0, 40.0, 24.0, 30.0))
    tracker.update(frame)
    return tracker.state_bytes()


@pytest.mark.parametrize(
    "scalars",
    [
        {"pos_x": 1e300},  # an IndexError when sampling
        {"pos_y": 2.0**63},
        {"scale": 1e6},  # a window of terabytes
        {"scale": 300.0},  # one update took 50 s and 10 GB
        {"base_w": 1e12},
        {"cell": 100_000, "window_px": "M*cell"},
    ],
)
def test_a_state_whose_geometry_no_tracker_writes_is_refused(scalars):
    from core import Tracker

    def edit(header):
        values = header["scalars"]
        for name, value in scalars.items():
            values[name] = values["M"] * scalars["cell"] if value == "M*cell" else value

    with pytest.raises(StateFormatError):
        Tracker.from_state(_reencode_header(_tracker_blob(), edit))


@pytest.mark.parametrize(
    "config",
    [
        {},
        {"preset": "baseline"},
        {"search_area_scale": 10.0},
        {"scale_step": 1.5},
        {"scale_step": 1.0},
        {"cell_size": 8},
        {"cell_size": 1, "filter_max_area": 10000},
    ],
)
def test_every_state_a_tracker_writes_is_within_the_checked_ranges(config):
    """The range checks refuse only what no tracker writes: states after init and after frames,
    for boxes at the edges and the whole frame, with the config knobs at their limits."""
    from core import Tracker, TrackerConfig

    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 255, (90, 120, 3), dtype=np.uint8) for _ in range(3)] + [
        np.zeros((90, 120, 3), np.uint8)
    ]
    for box in [
        (0.0, 0.0, 120.0, 90.0),
        (-10.0, -5.0, 20.0, 12.0),
        (110.0, 80.0, 30.0, 30.0),
        (50, 40, 1, 1),
    ]:
        tracker = Tracker(TrackerConfig(**{"preset": "full", **config}))
        tracker.init(frames[0], box)
        Tracker.from_state(tracker.state_bytes())
        for frame in frames[1:]:
            tracker.update(frame)
            Tracker.from_state(tracker.state_bytes())
