"""Golden outputs: every preset on two real 40-frame clips gives the stored boxes (within 1e-6 px),
PSRs and states. The clips are tests/golden/sequences (Crossing and Girl, frames 1-40); the stored
results are tests/golden/expected.json, written only on purpose by tests/golden/regenerate.py."""

from __future__ import annotations

import json

import numpy as np
import pytest
from golden.regenerate import CLIPS, EXPECTED, track

EXPECTED_RESULTS = json.loads(EXPECTED.read_text())


def test_every_preset_has_golden_outputs():
    from core.config import PRESETS

    assert set(EXPECTED_RESULTS) == set(PRESETS), "run tests/golden/regenerate.py after adding a preset"


@pytest.mark.parametrize("clip", CLIPS)
@pytest.mark.parametrize("preset", sorted(EXPECTED_RESULTS))
def test_preset_reproduces_its_golden_output(preset, clip):
    from core.deep import ModelFileError

    expected = EXPECTED_RESULTS[preset][clip]
    try:
        got = track(preset, clip)
    except ModelFileError as exc:
        pytest.skip(f"{preset} needs the deep models: {exc}")
    np.testing.assert_allclose(np.array(got["box"]), np.array(expected["box"]), rtol=0, atol=1e-6)
    # PSR is a float32 ratio of order 10-100, so its last bit is worth a few 1e-6: a relative
    # bound (a few ulps) on top of the absolute one. Seen: the deep presets' PSR moved by 2e-7
    # relative between two builds of the same ONNX models while every box stayed identical.
    np.testing.assert_allclose(np.array(got["psr"]), np.array(expected["psr"]), rtol=1e-6, atol=1e-5)
    assert got["state"] == expected["state"]
